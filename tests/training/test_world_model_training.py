"""World-model training (training/world_model.py): each window frame conditioned on its own camera, the
device-gathered batch's loss equals the host-gathered one, and (slow) the key experiment: it learns
the action condition."""

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
import synthetic_plane as sp  # tests/helpers/ (tests/conftest.py puts it on the path)
from wm_cases import make_actions, make_spec, make_tiny_wm

from wmdagger_jax import geometry, parallel
from wmdagger_jax.models.world_model import conditions, flow_training_loss
from wmdagger_jax.training.world_model import LatentWindows, build_windows, device_windows, make_loss_fn


@pytest.fixture(scope="module")
def tiny_wm():
  return make_tiny_wm()


def test_window_conditions_place_each_frame_at_its_own_camera():
  """condition_source="pose": the ray map of window frame i is camera i relative to the last context
  frame's camera (numpy: ΔO = o_i - o_{p-1}, ΔD = unit(R_i d - R_{p-1} d) per pixel); "action" is one step ahead."""
  p, q, size = 2, 3, 16
  eps = sp.make_episodes(2, 9, size=size, seed=3)
  lat = np.zeros((sum(len(e["image"]) for e in eps), 4, 4, 4), np.float32)
  spec = make_spec(p=p, q=q, size=size)
  cam, he = sp.make_camera(size), np.eye(4, dtype=np.float32)
  rays = np.asarray(geometry.pixel_rays(cam.resize(4, 4)))  # [4, 4, 3] the latent grid's rays
  for source, shift in (("pose", 0), ("action", 1)):
    win = build_windows(eps, lat, p, q, source)
    cond = np.asarray(conditions(spec, jnp.asarray(win.actions), cam, he))  # [N, p+q, 4, 4, 7]
    for n in (0, 4, len(win.grid) - 1):
      ep = eps[win.episode[n]]
      t0 = int(win.grid[n, 0]) - (0 if win.episode[n] == 0 else len(eps[0]["image"]))
      poses = np.concatenate([ep["pose"], ep["action"][-1:, :7]])  # pose[T] := the last action's target
      T = np.asarray(geometry.pose_to_matrix(poses[:, :3], poses[:, 3:7]))
      anchor = t0 + p - 1 + shift
      for i in range(p + q):
        ti = t0 + i + shift
        np.testing.assert_allclose(cond[n, i, ..., :3], np.broadcast_to(T[ti, :3, 3] - T[anchor, :3, 3], (4, 4, 3)),
                                   atol=1e-5)
        dd = rays @ T[ti, :3, :3].T - rays @ T[anchor, :3, :3].T  # the paper's unit direction shift
        nrm = np.linalg.norm(dd, axis=-1, keepdims=True)
        d_ref = np.where(nrm > 1e-6, dd / np.maximum(nrm, 1e-12), 0.0)
        np.testing.assert_allclose(cond[n, i, ..., 3:6], d_ref, atol=1e-5)


def test_device_gathered_batch_gives_the_host_gathered_loss(tiny_wm):
  """The world-model training gathers each step's windows on the device (make_loss_fn): the loss equals
  the flow loss of the same windows gathered on the host with numpy."""
  wm, params = tiny_wm  # p = 1, q = 2, latents 4 x 4 x 4
  graphdef = wm._dit_def
  r = np.random.default_rng(0)
  grid = np.stack([np.arange(i, i + 3) for i in range(20)])  # 20 windows of 3 frames over 22 latents
  win = LatentWindows(r.normal(size=(22, 4, 4, 4)).astype(np.float32), grid, make_actions(20, 3), None, np.zeros(20))
  cfg = ml_collections.ConfigDict(dict(timestep_sampling="logit_normal", logit_mean=0.0, logit_std=1.0,
                                       loss_weighting="none", cond_dropout=0.0, context_noise=0.0))
  cam, he = sp.make_camera(16), jnp.eye(4)
  rows = np.array([3, 17, 0, 9], np.int32)
  batch = {"rows": jnp.asarray(rows), **device_windows(win, parallel.make_mesh())}
  loss = jax.jit(make_loss_fn(wm, graphdef, cam, he, cfg))
  got, _ = loss(params["dit"], batch, jax.random.key(4))

  @jax.jit
  def host(dit_params, latents, actions):
    cond = wm.scaled_conditions(actions, cam, he)
    return flow_training_loss(wm.dit(dit_params), latents, cond, jax.random.key(4), context_frames=1)[0]

  ref = host(params["dit"], jnp.asarray(win.latents[win.grid[rows]]), jnp.asarray(win.actions[rows]))
  np.testing.assert_allclose(float(got), float(ref), rtol=1e-6)
  other, _ = loss(params["dit"], {**batch, "rows": jnp.asarray(rows[::-1])}, jax.random.key(4))
  assert abs(float(other) - float(got)) > 1e-4  # the rows choose the windows


def test_loss_fn_passes_the_world_model_sections_settings(monkeypatch, tiny_wm):
  """make_loss_fn hands the world_model section's loss settings (context_noise among them) to
  flow_training_loss, whose behaviour tests/models/test_world_model.py checks."""
  from wmdagger_jax.training import world_model as wm_training
  wm, params = tiny_wm
  seen = {}
  monkeypatch.setattr(wm_training, "flow_training_loss", lambda *a, **kw: seen.update(kw) or (0.0, {}))
  cfg = ml_collections.ConfigDict(dict(timestep_sampling="uniform", logit_mean=0.5, logit_std=2.0,
                                       loss_weighting="logit_normal", cond_dropout=0.1, context_noise=0.3))
  win = LatentWindows(np.zeros((3, 4, 4, 4), np.float32), np.array([[0, 1, 2]]), make_actions(1, 3), None,
                      np.zeros(1))
  batch = {"rows": jnp.asarray([0], jnp.int32), **device_windows(win, parallel.make_mesh())}
  make_loss_fn(wm, wm._dit_def, sp.make_camera(16), jnp.eye(4), cfg)(params["dit"], batch, jax.random.key(0))
  assert {k: seen[k] for k in cfg} == cfg.to_dict() and seen["context_frames"] == wm.spec.context_frames


@pytest.mark.slow
def test_learns_the_condition(tmp_path):
  """Train tokenizer + world model on synthetic eye-in-hand videos (about 30 min on 2 loaded CPU cores).

  Measured on 2 loaded CPU cores with each frame conditioned on its own pose (2026-12-13,
  bench/results/plane_condition_pose_cpu_2026-12-13.json): held-out flow loss with the true poses
  0.472 / 0.450 at lambda = 0.6 / 0.9 against 0.662 / 0.640 shuffled and 0.780 / 0.587 zero motion;
  sampled frames 16.35 dB true, 15.65 shuffled, 16.32 zero (copy-last 16.13). At this budget the
  pixel-level gap over "no motion" is within noise (it is clear on the GPU, RESULTS.md), so the test
  asserts the flow-loss gap and true > shuffled."""
  import wm_condition_experiment as exp
  r = exp.run(tmp_path, injection="concat", tok_steps=500, wm_steps=1500, train_episodes=24, log=lambda *_: None)
  for lam in (0.6, 0.9):  # the velocity uses the actions: >= 10% lower held-out flow loss
    for other in ("shuffled", "zero"):
      assert r[f"flow_loss_true_lam{lam}"] < 0.9 * r[f"flow_loss_{other}_lam{lam}"], r
  assert r["psnr_true"] > r["psnr_shuffled"] and r["ssim_true"] > r["ssim_shuffled"], r


def test_evaluate_condition_scores_the_objects_of_every_variant():
  """evaluate_condition with the scene's colour classes: per variant the objects' IoU of its frames
  against the truth, as objects.object_fidelity computes them on the same frames: a stub world model
  predicts the truth for a window's own actions and copies of its last context frame otherwise, so
  "true" is perfect (IoU 1), "zero" and "shuffled" are copy_last's, "recon" the stub's round trip."""
  from wmdagger_jax.aggregation import objects
  from wmdagger_jax.training.world_model import evaluate_condition
  rng = np.random.default_rng(0)
  n, p, q, size = 4, 2, 3, 16
  images = np.full((n * (p + q), size, size, 3), 180, np.uint8)
  for i in range(len(images)):  # an orange square that moves frame to frame
    x, y = rng.integers(0, size - 5, 2)
    images[i, y:y + 5, x:x + 5] = (230, 115, 38)
  grid = np.arange(n * (p + q)).reshape(n, p + q)
  acts = rng.normal(size=(n, p + q, 8)).astype(np.float32)
  win = LatentWindows(np.zeros((len(images), 2, 2, 1), np.float32), grid, acts, images, np.zeros(n, int))

  class Stub:
    spec = type("S", (), {"context_frames": p})

    def predict(self, params, ctx, a, camera, hand_eye, key, **kw):
      out = []
      for c, x in zip(ctx, np.asarray(a)):
        r = next(r for r in range(n) if np.array_equal(images[grid[r, :p]], c))  # the window of this context
        out.append(images[grid[r, p:]] if np.array_equal(acts[r], x) else np.repeat(c[-1:], q, 0))
      return np.stack(out)

    def reconstruct(self, params, frames, batch):
      return np.asarray(frames) // 2 * 2  # a near-exact round trip

  classes = objects.classes_from_albedos({"table": (0.7, 0.7, 0.7), "bag": (0.9, 0.45, 0.15)})
  out = evaluate_condition(Stub(), None, win, np.arange(n), None, None, jax.random.key(0), num_steps=1,
                           sampler="euler", classes=classes)
  truth = images[grid[:, p:]]
  copy = np.repeat(images[grid[:, p - 1:p]], q, 1)
  iou = lambda f: objects.object_fidelity(f, truth, classes)["bag"]["iou"]  # noqa: E731
  assert out["objects"]["true"] == {"bag": 1.0}
  assert out["objects"]["zero"] == out["objects"]["shuffled"] == out["objects"]["copy_last"] == {"bag": iou(copy)}
  assert out["objects"]["copy_last"]["bag"] < 0.9
  assert out["objects"]["recon"] == {"bag": iou(truth // 2 * 2)}
  assert "objects" not in evaluate_condition(Stub(), None, win, np.arange(n), None, None, jax.random.key(0),
                                             num_steps=1, sampler="euler")
