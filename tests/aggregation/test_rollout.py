"""Rollout alignment, D_virtual labels by hand, and synthesis -> filter (aggregation/synthesis.py,
virtual.py) end to end on the ray-cast plane scene (tests/helpers/synthetic_plane.py), where the exact
renderer is both an oracle world model and the ground-truth simulator."""

import concurrent.futures
import json

import cv2

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
import synthetic_plane as sp  # tests/helpers/ (tests/conftest.py puts it on the path)

from wmdagger_jax import config as wm_config
from wmdagger_jax import geometry
from wmdagger_jax.aggregation import fidelity, rollout, synthesis, virtual
from wmdagger_jax.aggregation.corrective import Plan
from wmdagger_jax.data import episodes as ep_lib
from wmdagger_jax.data import rlds
from wmdagger_jax.models import tokenizer as tok
from wmdagger_jax.models import world_model as wm_lib
from wmdagger_jax.models.dit import DiTSpec
from wmdagger_jax.models.tokenizer import TokenizerSpec

SIZE = 32


def _hand_episode(T=8):
  """Expert episode whose values identify the step: pose x = t, action x = t + 0.5, image = t."""
  pose = np.zeros((T, 7), np.float32)
  pose[:, 0], pose[:, 3] = np.arange(T), 1.0
  act = np.zeros((T, 8), np.float32)
  act[:, 0], act[:, 3], act[:, 7] = np.arange(T) + 0.5, 1.0, 1.0
  img = np.broadcast_to(np.arange(T, dtype=np.uint8)[:, None, None, None], (T, 16, 16, 3)).copy()
  cam = sp.make_camera(16)
  return {"image": img, "pose": pose, "gripper": np.ones(T, np.float32), "action": act, "task": "t",
          "source": "expert", "camera": geometry.camera_to_dict(cam), "hand_eye": np.eye(4, dtype=np.float32)}


def _hand_plan(m=3, k=2):
  syn = np.zeros((1, 2 * k, 8), np.float32)
  syn[0, :, 1] = 100 + np.arange(1, 2 * k + 1)  # a'_j identified by y = 100 + j
  syn[0, :, 3], syn[0, :, 7] = 1.0, 1.0
  return Plan(episode=np.array([0]), pivot=np.array([m]), actions=syn, direction=np.ones((1, 3)) / 3 ** .5,
              next_motion=np.ones((1, 3)), pivot_action=np.zeros((1, 8), np.float32),
              rotation_axis=np.zeros((1, 3), np.float32), step_scale=np.ones(1, np.float32),
              deviation_scale=np.ones(1, np.float32), step_length=np.float32(0.01), min_angle_deg=np.float32(120))


def test_psnr_against_opencv_with_broadcast_and_identical_frames():
  """rollout.psnr (integer sums, chunked) against cv2.PSNR frame by frame, across chunk borders, with a
  copy of one frame broadcast against a clip's frames, and 100 dB for identical frames."""
  rng = np.random.default_rng(0)
  pred = rng.integers(0, 256, (5, 3, 8, 8, 3), dtype=np.uint8)
  true = np.clip(pred.astype(np.int32) + rng.integers(-40, 41, pred.shape), 0, 255).astype(np.uint8)
  true[0, 0] = pred[0, 0]
  ref = np.array([[cv2.PSNR(p, t, 255.0) if not np.array_equal(p, t) else 100.0 for p, t in zip(pc, tc)]
                  for pc, tc in zip(pred, true)])
  for rows in (1, 4, 64):  # chunks of one frame, chunks across clips' borders, one chunk
    np.testing.assert_allclose(rollout.psnr(pred, true, rows=rows), ref, rtol=1e-10)
  assert rollout.psnr(pred, true)[0, 0] == 100.0
  pivot = pred[:, 0]
  ref_b = np.array([[cv2.PSNR(pivot[n], t, 255.0) if not np.array_equal(pivot[n], t) else 100.0 for t in true[n]]
                    for n in range(5)])
  np.testing.assert_allclose(rollout.psnr(pivot[:, None], true), ref_b, rtol=1e-10)
  with pytest.raises(ValueError):
    rollout.psnr(pred[:2], true)


def test_rollout_inputs_by_hand():
  ep, plan = _hand_episode(), _hand_plan(m=3, k=2)
  acts = rollout.rollout_actions([ep], plan.episode, plan.pivot, plan.actions, context=2)  # condition_source="pose"
  assert acts.shape == (1, 2 + 4, 8)
  # context frames I_2, I_3 with their own poses (x 2, 3; the anchor is the pivot pose x 3), then
  # Î_1 .. Î_4 at a'_1 .. a'_4 (y 101 .. 104).
  np.testing.assert_array_equal(acts[0, :, 0], [2, 3, 0, 0, 0, 0])
  np.testing.assert_array_equal(acts[0, :, 1], [0, 0, 101, 102, 103, 104])
  np.testing.assert_array_equal(acts[0, :2, 7], [1, 1])  # the context frames' observed gripper
  old = rollout.rollout_actions([ep], plan.episode, plan.pivot, plan.actions, context=2, condition_source="action")
  # frame i paired with action[i]: a_2 (x 2.5) and a'_1 (the action after I_3 = I_m); then
  # a'_2 .. a'_4 for Î_1 .. Î_3 and a_m (x 3.5) after Î_4, which is back at the pivot.
  np.testing.assert_array_equal(old[0, :, 0], [2.5, 0, 0, 0, 0, 3.5])
  np.testing.assert_array_equal(old[0, :, 1], [0, 101, 102, 103, 104, 0])
  with pytest.raises(ValueError, match="condition_source"):
    rollout.rollout_actions([ep], plan.episode, plan.pivot, plan.actions, context=2, condition_source="next")
  ctx = rollout.context_frames([ep], plan.episode, plan.pivot, context=2)
  np.testing.assert_array_equal(ctx[0, :, 0, 0, 0], [2, 3])
  np.testing.assert_array_equal(rollout.real_frames([ep], plan.episode, plan.pivot)[0, 0, 0, 0], 3)


@pytest.mark.parametrize("m,continuation,expected_len", [(3, 3, 2 + 3), (5, 3, 2 + 2), (3, 0, 2)])
def test_virtual_episode_labels_by_hand(m, continuation, expected_len):
  ep, plan = _hand_episode(T=8), _hand_plan(m=m, k=2)
  frames = np.broadcast_to((200 + np.arange(1, 5, dtype=np.uint8))[:, None, None, None], (4, 16, 16, 3))
  v = virtual.virtual_episode(ep, plan, 0, frames, continuation=continuation, similarity=0.7, encoder="pixels")
  ep_lib.validate_episode(v)
  assert len(v["image"]) == expected_len
  c = expected_len - 2  # continuation clipped to the episode end (T - 1 - m)
  # Frames: Î_3, Î_4, then I_{m+1} .. I_{m+c}.
  np.testing.assert_array_equal(v["image"][:, 0, 0, 0], [203, 204] + list(range(m + 1, m + 1 + c)))
  # Labels: a'_4 after Î_3, a_m after Î_4 (at the pivot), then a_{m+1} ...
  np.testing.assert_array_equal(v["action"][:, 1], [104] + [0] * (1 + c))
  np.testing.assert_array_equal(v["action"][1:, 0], np.arange(m, m + 1 + c) + 0.5)
  # Poses: Î_3 at a'_3, Î_4 at a'_4 (= the pivot pose in a real plan), then the expert's poses.
  np.testing.assert_array_equal(v["pose"][:2, 1], [103, 104])
  np.testing.assert_array_equal(v["pose"][2:, 0], np.arange(m + 1, m + 1 + c))
  assert v["source"] == "virtual" and v["meta"]["pivot"] == m and v["meta"]["num_recovery_frames"] == 2
  assert v["meta"]["similarity"] == pytest.approx(0.7)


# ------------------------------------------------------------------------------- plane scene, end to end


class PlaneWorld:
  """Oracle world model of the plane scene (WorldModel.rollout's signature): future frame j is rendered
  at its own per-frame vector (condition_source="pose": the frame's camera pose). corrupt: clip indices
  whose last frame is replaced by noise (a hallucination the filter must catch)."""

  def __init__(self, context, corrupt_every=0):
    self.spec = ml_collections.ConfigDict({"context_frames": context, "condition_source": "pose"})
    self.texture = sp.make_texture(0)
    self.corrupt_every = corrupt_every
    self.calls = 0

  def rollout(self, params, context, actions, camera, hand_eye, rng, num_steps, sampler, guidance=1.0):
    self.calls += 1
    self.guidance = guidance
    p = self.spec.context_frames
    acts = np.asarray(actions)
    out = np.stack([sp.render(a[p:, :7], camera, np.asarray(hand_eye), self.texture) for a in acts])
    if self.corrupt_every:
      noise = np.random.default_rng(int(acts[0, 0, 0] * 1e6) % 2 ** 31).integers(0, 256, out.shape[2:], np.uint8)
      for i in range(len(out)):
        if i % self.corrupt_every == 0:
          out[i, -1] = noise
    return out


def _plane_replay(camera, hand_eye, texture):
  def replay(sim_states, actions):
    return np.stack([sp.render(a[:, :7], camera, hand_eye, texture) for a in actions])
  return replay


@pytest.fixture(scope="module")
def plane_demos():
  eps = sp.make_episodes(3, 30, size=SIZE, seed=1, source="expert")
  for e in eps:
    e["sim_state"] = {"t": np.arange(len(e["image"]), dtype=np.int32)}
  return eps


def _config(tmp_threshold="mean"):
  c = wm_config.base_config(variant="tiny")
  c.data.context_frames = 2
  c.synthesis.update(num_samples=24, deviation_steps=3, batch_size=4, shard_size=10, continuation_steps=15,
                     workspace="none")  # the plane scene is not a sim task
  c.filter.update(encoder="pixels", threshold=tmp_threshold, batch_size=8, candidates="pixels",
                  divergence="absolute", divergence_psnr=15.0)
  return c


def test_recovery_images_by_hand():
  """'rollout': Î_{k+1..2k}; 'mirror': Î_{k-1} .. Î_1 then I_m (k = 1: I_m alone); another name refused."""
  for k in (1, 2, 4):
    frames = np.broadcast_to(np.arange(1, 2 * k + 1, dtype=np.uint8)[:, None, None, None], (2 * k, 3, 3, 3))
    pivot = np.full((3, 3, 3), 99, np.uint8)
    np.testing.assert_array_equal(virtual.recovery_images(frames, pivot)[:, 0, 0, 0], np.arange(k + 1, 2 * k + 1))
    np.testing.assert_array_equal(virtual.recovery_images(frames, pivot, "mirror")[:, 0, 0, 0],
                                  list(range(k - 1, 0, -1)) + [99])
  with pytest.raises(ValueError, match="synthesis.recovery_frames='reversed'"):
    virtual.recovery_images(frames, pivot, "reversed")


def test_virtual_episode_mirrored_by_hand():
  """recovery='mirror': the images at a'_3, a'_4 are Î_1 and the real I_m; poses, labels and the
  continuation as with the rollout's frames; meta says which."""
  ep, plan = _hand_episode(T=8), _hand_plan(m=3, k=2)
  frames = np.broadcast_to((200 + np.arange(1, 5, dtype=np.uint8))[:, None, None, None], (4, 16, 16, 3))
  a = virtual.virtual_episode(ep, plan, 0, frames, continuation=3, similarity=0.7, encoder="pixels")
  b = virtual.virtual_episode(ep, plan, 0, frames, continuation=3, similarity=0.7, encoder="pixels", recovery="mirror")
  ep_lib.validate_episode(b)
  np.testing.assert_array_equal(b["image"][:, 0, 0, 0], [201, 3, 4, 5, 6])
  for key in ("pose", "gripper", "action"):
    np.testing.assert_array_equal(a[key], b[key])
  np.testing.assert_array_equal(a["image"][2:], b["image"][2:])
  assert a["meta"]["recovery_frames"] == "rollout" and b["meta"]["recovery_frames"] == "mirror"


def test_synthesis_samples_with_its_own_guidance_or_the_world_models(plane_demos, tmp_path):
  """synthesis.guidance reaches the world model's rollout (and synthesis.json); at 0 the world model's
  own world_model.guidance does."""
  cam, he = sp.make_camera(SIZE), np.eye(4, dtype=np.float32)
  for own, wm_guidance, expected in ((2.5, 1.5, 2.5), (0.0, 1.5, 1.5), (0.0, 1.0, 1.0)):
    cfg = _config()
    cfg.synthesis.update(num_samples=4, shard_size=4, guidance=own)
    cfg.world_model.update(cond_dropout=0.1, guidance=wm_guidance)
    wm_config.validate_config(cfg)
    world = PlaneWorld(2)
    info = synthesis.synthesize(cfg, plane_demos, tmp_path / f"s{own}_{wm_guidance}", world_model=(world, {}, cam, he))
    assert world.calls == 1 and world.guidance == expected and info["guidance"] == expected


class KeyWorld(PlaneWorld):
  """PlaneWorld whose frames also carry which sample they are: every future frame's first pixel holds a
  number made from the rollout's key (its key data's sum mod 251), so a test can tell draws apart."""

  def rollout(self, params, context, actions, camera, hand_eye, rng, num_steps, sampler, guidance=1.0):
    out = super().rollout(params, context, actions, camera, hand_eye, rng, num_steps, sampler, guidance)
    out[:, :, 0, 0, 0] = int(np.asarray(jax.random.key_data(rng), np.uint64).sum() % 251)
    return out


def test_frame_draws_by_hand():
  """Deviation frames from draw 0, recovery frame k + j from draw j mod D; D outside [1, k] refused."""
  np.testing.assert_array_equal(synthesis.frame_draws(4, 1), [0] * 8)
  np.testing.assert_array_equal(synthesis.frame_draws(4, 3), [0, 0, 0, 0, 0, 1, 2, 0])
  np.testing.assert_array_equal(synthesis.frame_draws(3, 3), [0, 0, 0, 0, 1, 2])
  for bad in (0, 5):
    with pytest.raises(ValueError, match=f"synthesis.draws={bad} must be in"):
      synthesis.frame_draws(4, bad)


def test_synthesis_draws_take_each_recovery_frame_from_its_own_sample(plane_demos, tmp_path):
  """synthesis.draws = 3, k = 3: the world model is called three times a batch with distinct keys; the
  deviation frames and Î_{k+1} are the first draw's, Î_{k+2} and Î_{k+3} the second's and third's, every
  other pixel the same rendering as at draws = 1; draws = 1 (the default) calls it once and matches
  the first draw; a draw count above k is refused by the config's validation."""
  cam, he = sp.make_camera(SIZE), np.eye(4, dtype=np.float32)
  out = {}
  for draws in (1, 3):
    cfg = _config()
    cfg.synthesis.update(num_samples=4, shard_size=4, draws=draws)
    wm_config.validate_config(cfg)
    world = KeyWorld(2)
    info = synthesis.synthesize(cfg, plane_demos, tmp_path / f"d{draws}", world_model=(world, {}, cam, he))
    assert world.calls == draws and info["draws"] == draws
    out[draws] = synthesis.read_shards(tmp_path / f"d{draws}", 4, 4)["frames"]
  one, three = out[1], out[3]
  tag1, tag3 = one[:, :, 0, 0, 0], three[:, :, 0, 0, 0]
  first, second, third = tag3[0, 0], tag3[0, 4], tag3[0, 5]
  assert len({int(first), int(second), int(third)}) == 3  # three distinct samples
  np.testing.assert_array_equal(tag3, np.broadcast_to([first] * 4 + [second, third], tag3.shape))
  np.testing.assert_array_equal(tag1, np.full(tag1.shape, first))  # draw 0 is the draws = 1 sample
  mask = np.ones(one.shape, bool)
  mask[:, :, 0, 0, 0] = False
  np.testing.assert_array_equal(one[mask], three[mask])  # the same renderings elsewhere
  bad = _config()
  bad.synthesis.draws = 4  # k = 3
  with pytest.raises(wm_config.ConfigError, match="synthesis.draws must be <= synthesis.deviation_steps"):
    wm_config.validate_config(bad)


def test_synthesize_and_filter_on_plane(plane_demos, tmp_path):
  cfg = _config()
  cam = sp.make_camera(SIZE)
  he = np.eye(4, dtype=np.float32)
  world = PlaneWorld(2, corrupt_every=3)
  synth_dir, filt_dir = tmp_path / "synthesize", tmp_path / "filter"
  replay = _plane_replay(cam, he, sp.make_texture(0))
  info = synthesis.synthesize(cfg, plane_demos, synth_dir, world_model=(world, {}, cam, he), replay=replay)
  assert info["num_shards"] == 3 and info["shards_computed_now"] == 3 and info["ground_truth"]
  assert world.calls == 3 + 3 + 1  # ceil(10/4) + ceil(10/4) + ceil(4/4) batched calls
  # A restarted run skips complete shards.
  (synth_dir / "shards" / "shard_00001.npz").unlink()
  info = synthesis.synthesize(cfg, plane_demos, synth_dir, world_model=(world, {}, cam, he), replay=replay)
  assert info["shards_computed_now"] == 1
  shards = rollout.read_shards(synth_dir / "shards", 3)
  assert shards["frames"].shape == (24, 6, SIZE, SIZE, 3)
  plan = Plan.load(synth_dir / "plan.npz")
  real = rollout.real_frames(plane_demos, plan.episode, plan.pivot)
  # Corrupted by PlaneWorld: batch-local indices 0 and 3 of each 4-clip batch (10-clip shards). With an oracle world model the terminal frame is exactly the real frame I_m (back at pose m) ...
  rows_ok = [i for i in range(24) if (i % 10) % 4 % 3 != 0]
  np.testing.assert_array_equal(shards["frames"][rows_ok, -1], real[rows_ok])
  np.testing.assert_array_equal(shards["frames"][rows_ok], shards["true_frames"][rows_ok])
  # A static scene rendered exactly at each pose: the deviation frames mirrored are the recovery frames
  # themselves, and the last one is I_m (the recovery retraces the deviation back to the pivot pose).
  for r in rows_ok:
    np.testing.assert_array_equal(virtual.recovery_images(shards["frames"][r], real[r], "mirror"),
                                  virtual.recovery_images(shards["frames"][r], real[r]))

  filt_dir.mkdir()
  summary = virtual.run_filter(cfg, plane_demos, synth_dir, filt_dir, wm_bundle=None)
  assert summary["encoder"] == "pixels"
  corrupted = np.array([(i % 10) % 4 % 3 == 0 for i in range(24)])
  z = np.load(filt_dir / "filter.npz")
  np.testing.assert_array_equal(z["keep"], ~corrupted)  # the mean threshold removes exactly the noise
  # each clip's PSNR against the simulator, by a plain numpy PSNR: exact (100 dB) where not corrupted
  gen, tru = shards["frames"].astype(np.float64), shards["true_frames"].astype(np.float64)
  mse_clip = ((gen - tru) ** 2).mean(axis=(2, 3, 4))  # [N, 2k]
  psnr_clip = np.where(mse_clip > 0, 10 * np.log10(255.0 ** 2 / np.maximum(mse_clip, 1e-12)), 100.0)
  np.testing.assert_allclose(z["true_terminal_psnr"], psnr_clip[:, -1], atol=1e-3)
  np.testing.assert_allclose(z["true_recovery_psnr"], psnr_clip[:, 3:].mean(1), atol=1e-3)
  assert (z["true_terminal_psnr"][~corrupted] == 100.0).all() and (z["true_terminal_psnr"][corrupted] < 30).all()
  assert summary["precision"] == 1.0 and summary["recall"] == 1.0
  rep = json.loads((filt_dir / "filter.json").read_text())
  fid = rep["ground_truth"]["fidelity"]
  assert len(fid["psnr_per_frame"]) == 6 and fid["psnr_per_frame"][0] == pytest.approx(100.0)
  src = fid["sources"]
  assert set(src) == {"world_model", "copy_pivot", "reproject", "reproject_wm"}  # no tokenizer: no world-model bundle
  # the reprojection's holes filled from the clips' frames, the truth itself in 16 of 24 clips: above the
  # inpainted reprojection at every pose but the pivot's own (no hole there)
  assert all(a > b for a, b in zip(src["reproject_wm"]["psnr_per_frame"][:-1], src["reproject"]["psnr_per_frame"]))
  assert src["reproject_wm"]["psnr_per_frame"][-1] == pytest.approx(100.0)
  # I_m reprojected through the plane scene's table: all but the image's edges and the tiles' borders right
  assert src["reproject"]["recovery_psnr_mean"] > src["copy_pivot"]["recovery_psnr_mean"] + 3
  assert src["reproject"]["psnr_per_frame"][-1] == pytest.approx(100.0)  # a'_2k is the pivot's own pose
  assert src["world_model"]["psnr_per_frame"] == fid["psnr_per_frame"]
  # copy I_m, scored by a plain numpy PSNR per clip and frame: the plane's truth at a'_2k is I_m itself
  true = shards["true_frames"].astype(np.float64)
  mse = ((true - real[:, None].astype(np.float64)) ** 2).mean(axis=(2, 3, 4))
  ref = np.where(mse > 0, 10 * np.log10(255.0 ** 2 / np.maximum(mse, 1e-12)), 100.0)
  np.testing.assert_allclose(src["copy_pivot"]["psnr_per_frame"], ref.mean(0), atol=1e-3)
  assert src["copy_pivot"]["psnr_per_frame"][-1] == pytest.approx(100.0)
  assert src["copy_pivot"]["recovery_psnr_mean"] == pytest.approx(ref[:, 3:].mean())
  assert rep["ground_truth"]["candidates"]["pixels"]["auroc_good"] == pytest.approx(1.0)
  assert (filt_dir / "figures" / "fidelity.png").exists()
  d_virtual = rlds.read_episodes(str(filt_dir / "d_virtual"))
  assert len(d_virtual) == int((~corrupted).sum()) == summary["num_virtual_episodes"]
  for v in d_virtual:
    ep_lib.validate_episode(v)
    assert v["source"] == "virtual" and v["meta"]["encoder"] == "pixels"
    e, m = v["meta"]["source_episode"], v["meta"]["pivot"]
    # recovery frames k+1..2k then the real continuation; the frame at index k-1 is back at pose m
    np.testing.assert_array_equal(v["image"][2], plane_demos[e]["image"][m])
    np.testing.assert_allclose(v["pose"][2], plane_demos[e]["pose"][m], atol=1e-6)
    np.testing.assert_array_equal(v["action"][2], plane_demos[e]["action"][m])
    assert len(v["image"]) == 3 + min(15, 30 - 1 - m)


@pytest.mark.slow
def test_batched_rollout_with_the_real_world_model():
  """The real WorldModel (random weights): autoregressive 2k > q, padded last batch, one compilation."""
  c = wm_config.base_config(variant="tiny")
  c.world_model.update(hidden_size=32, depth=1, num_heads=2)
  c.tokenizer.update(base_channels=8)
  spec = wm_lib.WorldModelSpec.from_config(c, image_size=(16, 16))
  wm = wm_lib.WorldModel(spec, tok.LatentStats.identity(spec.tokenizer.latent_channels), np.ones(7))
  params = jax.jit(wm.init_params)(jax.random.key(0))
  roll = rollout.BatchedRollout(wm, params, sp.make_camera(16), np.eye(4, dtype=np.float32), batch_size=2,
                                num_steps=1, sampler="euler")
  p, k = spec.context_frames, 3  # 2k = 6 > q = 4
  ctx = np.random.default_rng(0).integers(0, 256, (3, p, 16, 16, 3), dtype=np.uint8)
  acts = np.tile(np.array([0, 0, 0.3, 1, 0, 0, 0, 1], np.float32), (3, p + 2 * k, 1))
  out = roll(ctx, acts, jax.random.key(1))
  assert out.shape == (3, 2 * k, 16, 16, 3) and out.dtype == np.uint8
  assert wm._rollout._cache_size() == 1


def test_auto_divergence_threshold_is_the_tokenizer_ceiling_minus_the_margin():
  """filter.divergence="auto": a stand-in tokenizer whose reconstruction is off by 8 grey levels
  everywhere has PSNR 20 log10(255 / 8) = 30.07 dB, so the threshold is 30.07 - 6 dB."""
  class Off8:
    reconstruct = wm_lib.WorldModel.reconstruct  # decode(encode(x)) of the two below
    spec = wm_lib.WorldModelSpec(1, 1, (8, 8), TokenizerSpec(), DiTSpec(latent_hw=(2, 2)))

    def encode(self, params, x):
      return jnp.asarray(x, jnp.float32)

    def decode(self, params, z):
      return jnp.clip(z + 8.0, 0, 255).astype(jnp.uint8)

  f = ml_collections.ConfigDict({"divergence": "auto", "divergence_margin_db": 6.0, "divergence_psnr": 22.0})
  frames = np.random.default_rng(0).integers(0, 240, (5, 8, 8, 3)).astype(np.uint8)
  thr, ceiling = fidelity.divergence_threshold(f, frames, lambda: (Off8(), {"tokenizer": None}), batch=2)
  assert ceiling == pytest.approx(20 * np.log10(255 / 8), abs=1e-6) and thr == pytest.approx(ceiling - 6.0)
  f.divergence = "absolute"
  assert fidelity.divergence_threshold(f, frames, None) == (22.0, None)
  # a "pixels" tokenizer is exact (no ceiling to subtract the margin from): "auto" is "absolute"
  f.divergence = "auto"
  exact = Off8()
  exact.spec = wm_lib.WorldModelSpec(1, 1, (8, 8), TokenizerSpec(1, 3, 8, kind="pixels"), DiTSpec(latent_hw=(8, 8)))
  assert fidelity.divergence_threshold(f, frames, lambda: (exact, {"tokenizer": None})) == (22.0, None)
  # the caller's round trip (here one off by 16 levels) is used instead of making another one
  f.divergence = "auto"
  given = (frames.astype(int) + 16).astype(np.uint8)
  thr16, ceiling16 = fidelity.divergence_threshold(f, frames, lambda: (Off8(), {"tokenizer": None}),
                                                   terminal_round_trip=given)
  assert ceiling16 == pytest.approx(20 * np.log10(255 / 16), abs=1e-6) and thr16 == pytest.approx(ceiling16 - 6.0)
  np.testing.assert_array_equal(fidelity.round_trip(frames[None], lambda: (Off8(), {"tokenizer": None}), batch=2)[0],
                                frames + 8)  # round_trip: decode(encode(x)) of frames of any leading shape


def test_change_fidelity_measures_how_much_of_the_true_change_a_frame_carries():
  """change_fidelity: the truth carries all its change (gain 1, cosine 1), copies of I_m none (gain 0),
  I_m + half the change half (0.5, cosine 1), I_m - the change -1; a random source against a brute-force
  loop over clips (unblurred, sigma=0); the recovery entries pool frames k+1..2k; recovery_fidelity scores
  only those; with the default blur a blurred copy of I_m carries almost nothing of a shift and a blurred
  truth almost all of it."""
  r = np.random.default_rng(0)
  n, two_k, hw = 5, 4, 6
  m = r.integers(80, 170, (n, hw, hw, 3)).astype(np.uint8)
  delta = 2 * r.integers(-20, 21, (n, two_k, hw, hw, 3))
  delta[:, 0] = 0  # a frame that did not move: its entries are None
  true = (m[:, None] + delta).astype(np.uint8)
  half = (m[:, None] + delta // 2).astype(np.uint8)
  back = (m[:, None] - delta).astype(np.uint8)
  copy = np.repeat(m[:, None], two_k, 1)
  f = lambda x: fidelity.change_fidelity({"x": x}, true, m, sigma=0)["x"]  # noqa: E731
  assert f(true)["change_gain_per_frame"] == [None, 1.0, 1.0, 1.0] and f(true)["recovery_change_cosine"] == 1.0
  assert f(copy)["change_gain_per_frame"] == [None, 0.0, 0.0, 0.0] and f(copy)["recovery_change_gain"] == 0.0
  np.testing.assert_allclose(f(half)["change_gain_per_frame"][1:], 0.5)
  np.testing.assert_allclose(f(half)["recovery_change_cosine"], 1.0)
  np.testing.assert_allclose(f(back)["recovery_change_gain"], -1.0)
  noisy = r.integers(0, 256, true.shape).astype(np.uint8)
  got = f(noisy)
  c = noisy.astype(float) - m[:, None].astype(float)
  t = true.astype(float) - m[:, None].astype(float)
  for j in range(1, two_k):
    dots = [float(np.sum(c[i, j] * t[i, j])) for i in range(n)]
    tts = [float(np.sum(t[i, j] ** 2)) for i in range(n)]
    cos = [dots[i] / np.sqrt(tts[i] * float(np.sum(c[i, j] ** 2))) for i in range(n)]
    assert got["change_gain_per_frame"][j] == pytest.approx(sum(dots) / sum(tts), abs=1e-4)
    assert got["change_cosine_per_frame"][j] == pytest.approx(np.mean(cos), abs=1e-4)
  rec = [j for j in range(two_k // 2, two_k)]
  pooled = sum(float(np.sum(c[:, j] * t[:, j])) for j in rec) / sum(float(np.sum(t[:, j] ** 2)) for j in rec)
  assert got["recovery_change_gain"] == pytest.approx(pooled, rel=1e-6)
  both = fidelity.change_fidelity({"half": half, "noisy": noisy}, true, m)  # blurred by default; one pass
  assert both["half"]["recovery_change_gain"] == pytest.approx(0.5, abs=1e-4)  # linear
  assert both["noisy"] == fidelity.change_fidelity({"noisy": noisy}, true, m)["noisy"]  # sources do not mix
  with concurrent.futures.ThreadPoolExecutor(2) as pool:  # the sources scored side by side: the same figures
    assert fidelity.change_fidelity({"half": half, "noisy": noisy, "still": noisy[:, 0]}, true, m, pool=pool) == \
        fidelity.change_fidelity({"half": half, "noisy": noisy, "still": noisy[:, 0]}, true, m)
  still = noisy[:, 1]  # one frame a clip held at every j, given as [N, H, W, 3], blurred once: as its repeat
  assert fidelity.change_fidelity({"x": still}, true, m) == \
      fidelity.change_fidelity({"x": np.repeat(still[:, None], two_k, 1)}, true, m)
  rf = fidelity.recovery_fidelity(noisy, true, m)
  assert rf["change_gain_per_frame"][:2] == [None, None]
  assert rf["recovery_change_gain"] == pytest.approx(both["noisy"]["recovery_change_gain"])
  assert "change_gain_per_frame" not in fidelity.fidelity(noisy, true)
  src = fidelity.fidelity_sources(noisy, true, m)  # every source with its entries, copy_pivot's 0
  assert src["world_model"]["recovery_change_gain"] == both["noisy"]["recovery_change_gain"]
  assert src["copy_pivot"]["recovery_change_gain"] == 0.0 and src["world_model"]["psnr_per_frame"] == \
      fidelity.fidelity(noisy, true)["psnr_per_frame"]
  # a textured frame shifted 3 px: its blurred copy (cv2, 1.5 px) scores near 0 against the shift, the
  # blurred shifted frame near 1, once the default blur (64 / 32 = 2 px) is applied to all three
  tex = cv2.resize(r.integers(0, 256, (20, 20, 3)).astype(np.uint8), (80, 80), interpolation=cv2.INTER_CUBIC)
  piv = tex[None, 8:72, 8:72]
  shifted = np.stack([tex[8:72, 8 + d:72 + d] for d in (1, 2, 3, 3)])[None]
  blur = lambda x: np.stack([cv2.GaussianBlur(np.ascontiguousarray(i), (0, 0), 1.5) for i in x])  # noqa: E731
  copy_b = np.repeat(blur(piv)[:, None], 4, 1)
  shift_b = blur(shifted[0])[None]
  default = lambda x: fidelity.change_fidelity({"x": x}, shifted, piv)["x"]["recovery_change_gain"]  # noqa: E731
  raw = lambda x: fidelity.change_fidelity({"x": x}, shifted, piv, sigma=0)["x"]["recovery_change_gain"]  # noqa: E731
  assert default(copy_b) < 0.15 < raw(copy_b) and default(shift_b) > 0.85 > raw(shift_b)  # 0.12 / 0.19, 0.88 / 0.80


def test_candidates_reuse_the_filters_own_similarities():
  """evaluate_candidates with `known` similarities of an encoder gives what computing them again gives,
  and uses them (a made-up similarity, minus the terminal PSNR, ranks the clips exactly backwards)."""
  r = np.random.default_rng(1)
  true_term = r.integers(0, 256, (12, 16, 16, 3), dtype=np.uint8)
  noise = r.integers(-60, 61, true_term.shape) * (np.arange(12) % 4)[:, None, None, None]
  terminal = np.clip(true_term.astype(np.int32) + noise, 0, 255).astype(np.uint8)
  cfg = wm_config.base_config("push", "tiny")
  cfg.filter.divergence, cfg.filter.divergence_psnr = "absolute", 20.0
  args = (cfg, ["pixels"], terminal, true_term, true_term, None)
  fresh = fidelity.evaluate_candidates(*args)
  reused = fidelity.evaluate_candidates(*args, known={"pixels": fresh["_sims"]["pixels"]})
  assert reused["candidates"] == fresh["candidates"]
  made_up = fidelity.evaluate_candidates(*args, known={"pixels": -rollout.psnr(terminal, true_term)})
  assert made_up["candidates"]["pixels"]["spearman_sim_psnr"] == pytest.approx(-1.0)


def test_candidates_rank_the_clips_object_iou_against_scipy_on_the_finite_clips():
  """clip_objects: per candidate Spearman's rho of its similarity with each object's per-clip IoU, over
  the clips where the IoU is defined (scipy on those); an object no clip shows gets None."""
  from scipy import stats
  r = np.random.default_rng(2)
  true_term = r.integers(0, 256, (12, 16, 16, 3), dtype=np.uint8)
  terminal = np.clip(true_term.astype(np.int32) + r.integers(-40, 41, true_term.shape), 0, 255).astype(np.uint8)
  cfg = wm_config.base_config("push", "tiny")
  cfg.filter.divergence, cfg.filter.divergence_psnr = "absolute", 20.0
  sim = r.normal(size=12)
  iou = np.stack([r.uniform(size=12), np.full(12, np.nan)], -1)
  iou[[1, 5], 0] = np.nan
  got = fidelity.evaluate_candidates(cfg, ["pixels"], terminal, true_term, true_term, None, known={"pixels": sim},
                                     clip_objects=(np.array(["bag", "zone"]), iou))["candidates"]["pixels"]
  ok = np.isfinite(iou[:, 0])
  assert got["spearman_sim_object_iou"]["bag"] == pytest.approx(stats.spearmanr(sim[ok], iou[ok, 0]).statistic)
  assert got["spearman_sim_object_iou"]["zone"] is None
  assert "spearman_sim_object_iou" not in fidelity.evaluate_candidates(
      cfg, ["pixels"], terminal, true_term, true_term, None, known={"pixels": sim})["candidates"]["pixels"]


def test_filter_and_clips_take_the_mirrored_frames_when_configured(plane_demos, tmp_path):
  """synthesis.recovery_frames='mirror' reaches D_virtual (the filter stage) and RunDir.clips (w/o
  Filter, the oracle): a clip whose rollout ends in noise gets the real I_m at a'_2k instead, and the
  filter still scores the rollout's own terminal frame (the noisy clips are still the ones it drops)."""
  from wmdagger_jax import pipeline
  from wmdagger_jax.rundir import RunDir
  cam, he = sp.make_camera(SIZE), np.eye(4, dtype=np.float32)
  cfg = _config()
  cfg.synthesis.update(num_samples=12, recovery_frames="mirror")
  synth_dir, filt_dir = tmp_path / "synthesize", tmp_path / "filter"
  synthesis.synthesize(cfg, plane_demos, synth_dir, world_model=(PlaneWorld(2, corrupt_every=3), {}, cam, he))
  filt_dir.mkdir()
  summary = virtual.run_filter(cfg, plane_demos, synth_dir, filt_dir, wm_bundle=None)
  for d, s in ((synth_dir, {}), (filt_dir, summary)):
    (d / pipeline.MARKER).write_text(json.dumps({"summary": s}))
  plan = Plan.load(synth_dir / "plan.npz")
  real = rollout.real_frames(plane_demos, plan.episode, plan.pivot)
  frames = rollout.read_shards(synth_dir / "shards", 2)["frames"]
  corrupted = np.array([(i % 10) % 4 % 3 == 0 for i in range(12)])
  np.testing.assert_array_equal(np.load(filt_dir / "filter.npz")["keep"], ~corrupted)
  k = cfg.synthesis.deviation_steps
  kept = rlds.read_episodes(str(filt_dir / "d_virtual"))
  every = RunDir(tmp_path).clips(cfg, plane_demos)
  assert len(kept) == int((~corrupted).sum()) and len(every) == 12
  for ep in kept + every:
    r = ep["meta"]["clip"]
    assert ep["meta"]["recovery_frames"] == "mirror"
    np.testing.assert_array_equal(ep["image"][:k], virtual.recovery_images(frames[r], real[r], "mirror"))
    np.testing.assert_array_equal(ep["image"][k - 1], real[r])
  assert any(not np.array_equal(frames[r, -1], real[r]) for r in np.flatnonzero(corrupted))  # the noise was there
