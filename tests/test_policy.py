"""Policy: masked MSE vs numpy, augmentation vs a brute-force crop search, a memorisation run
(loss falls, the step compiles once), save/load round trip and chunk execution."""

import pathlib

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from wmdagger_jax import config as wm_config
from wmdagger_jax import geometry
from wmdagger_jax import policy_training as pt
from wmdagger_jax.data import windows
from wmdagger_jax.models import policy as pm

IMG = 32


def make_episode(rng, T=12, task="push"):
  """A synthetic expert episode: the image encodes the step (a moving bright square), the pose moves
  along a line and turns slowly about z; action[t] = pose[t + 1] (last repeated)."""
  img = np.full((T, IMG, IMG, 3), 30, np.uint8)
  for t in range(T):
    y = 2 + 2 * t % (IMG - 8)
    img[t, y:y + 6, 4 + t:10 + t] = 220
  img[..., 2] = rng.integers(0, 60)
  t_ = np.stack([0.3 + 0.01 * np.arange(T), 0.05 * np.ones(T), 0.2 - 0.005 * np.arange(T)], -1)
  ang = 0.02 * np.arange(T)
  q = np.stack([np.cos(ang / 2), 0 * ang, 0 * ang, np.sin(ang / 2)], -1)
  pose = np.concatenate([t_, q], -1).astype(np.float32)
  grip = np.where(np.arange(T) < T // 2, 1.0, 0.0).astype(np.float32)
  nxt = np.minimum(np.arange(T) + 1, T - 1)
  action = np.concatenate([pose[nxt], grip[nxt, None]], -1).astype(np.float32)
  K = np.array([[IMG, 0, IMG / 2], [0, IMG, IMG / 2], [0, 0, 1]], np.float32)
  return {"image": img, "pose": pose, "gripper": grip, "action": action, "task": task, "source": "expert",
          "camera": geometry.camera_to_dict(geometry.pinhole(K, IMG, IMG)), "hand_eye": np.eye(4, dtype=np.float32)}


def tiny_config(head="mse", steps=120):
  c = wm_config.base_config()
  wm_config.apply_tiny(c)
  c.sim.image_size = (IMG, IMG)
  c.policy.update(horizon=4, execute_steps=2, head=head, encoder_channels=(8, 16), hidden_size=64, steps=steps,
                  batch_size=16, warmup_steps=5, learning_rate=3e-3, augment_shift=0, color_jitter=0.0,
                  ema_decay=0.0, checkpoint_every=1000)
  c.run.log_every = 10
  return c


def test_masked_mse_matches_numpy():
  r = np.random.default_rng(0)
  pred, tgt = r.normal(size=(5, 4, 10)), r.normal(size=(5, 4, 10))
  mask = r.random((5, 4)) > 0.3
  ref = sum(((pred[b, i] - tgt[b, i]) ** 2).sum() for b in range(5) for i in range(4) if mask[b, i]) / mask.sum()
  got = float(pm.masked_mse(jnp.asarray(pred, jnp.float32), jnp.asarray(tgt, jnp.float32), jnp.asarray(mask)))
  assert got == pytest.approx(ref, rel=1e-5)
  # no padding: the paper's E[1/H sum_i ||.||^2]
  full = float(pm.masked_mse(jnp.asarray(pred), jnp.asarray(tgt), jnp.ones((5, 4))))
  assert full == pytest.approx(np.mean(((pred - tgt) ** 2).sum(-1)), rel=1e-5)


def test_augment_shift_is_an_edge_padded_crop():
  r = np.random.default_rng(1)
  imgs = r.integers(0, 256, (4, 16, 16, 3)).astype(np.uint8)
  assert np.allclose(pm.augment(jax.random.key(0), jnp.asarray(imgs), 0, 0.0), imgs / 255.0)
  out = np.asarray(pm.augment(jax.random.key(3), jnp.asarray(imgs), 3, 0.0))
  offsets = []
  for b in range(4):
    padded = np.pad(imgs[b], ((3, 3), (3, 3), (0, 0)), mode="edge") / 255.0
    hits = [(dy, dx) for dy in range(7) for dx in range(7)
            if np.allclose(padded[dy:dy + 16, dx:dx + 16], out[b], atol=1e-6)]
    assert hits, f"image {b} is no crop of its edge-padded original"
    offsets.append(hits[0])
  assert len(set(offsets)) > 1  # offsets differ per image
  jit = np.asarray(pm.augment(jax.random.key(3), jnp.asarray(imgs), 0, 0.3))
  assert jit.min() >= 0 and jit.max() <= 1 and not np.allclose(jit, imgs / 255.0)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
  r = np.random.default_rng(0)
  eps = [make_episode(r) for _ in range(2)]
  out = tmp_path_factory.mktemp("policy")
  cfg = tiny_config(steps=90)
  logs = []
  orig = pt.make_loss

  def wrapped_make_loss(graphdef, pc):
    return chex.assert_max_traces(orig(graphdef, pc), n=1)  # the loss is traced once: one compile

  pt.make_loss = wrapped_make_loss
  try:
    summary = pt.train_policy(eps, out, cfg, seed=0, log=lambda s, v: logs.append((s, v["loss"])))
  finally:
    pt.make_loss = orig
  return eps, out, cfg, summary, logs


def test_memorisation_loss_decreases_and_compiles_once(trained):
  _, _, _, summary, logs = trained
  assert summary["steps"] == 90
  first, last = logs[0][1], logs[-1][1]
  assert last < 0.1 * first, logs


def test_load_policy_acts_like_the_expert(trained):
  eps, out, cfg, _, _ = trained
  policy = pt.load_policy(out)
  assert policy.horizon == 4 and policy.execute_steps == 2
  ep = eps[0]
  chunk = np.asarray(policy.jitted(jnp.asarray(ep["image"]), jnp.asarray(ep["pose"])))  # [T, 4, 8]
  assert chunk.shape == (12, 4, 8)
  # the expert's absolute chunk at every step (last action repeated past the end)
  T = len(ep["action"])
  ref = np.stack([ep["action"][np.minimum(np.arange(t, t + 4), T - 1)] for t in range(T)])
  valid = (np.arange(T)[:, None] + np.arange(4)[None]) < T  # padded steps are not supervised (masked)
  assert np.abs(chunk[..., :3] - ref[..., :3])[valid].max() < 0.01  # metres
  dots = np.abs((chunk[..., 3:7] * ref[..., 3:7]).sum(-1))
  assert dots[valid].min() > 0.999
  assert np.abs(chunk[..., 7] - ref[..., 7])[valid].max() < 0.25
  # same result without jit, and it is the unnormalised network output through chunk_to_absolute
  direct = policy(ep["image"][:3], ep["pose"][:3])
  raw = policy.normalized_chunk(jnp.asarray(ep["image"][:3]), jnp.asarray(ep["pose"][:3]))
  manual = windows.chunk_to_absolute(ep["pose"][:3], windows.unnormalize(raw, policy.action_stats),
                                     policy.action_mode, policy.rotation_repr)
  np.testing.assert_allclose(np.asarray(direct), np.asarray(manual), atol=1e-5)
  np.testing.assert_allclose(np.asarray(direct), chunk[:3], atol=1e-4)


def test_resume_is_a_noop_when_complete(trained):
  eps, out, cfg, summary, _ = trained
  again = pt.train_policy(eps, out, cfg, seed=0)
  assert again["steps"] == summary["steps"]


def test_flow_head_trains_and_samples(tmp_path):
  r = np.random.default_rng(2)
  eps = [make_episode(r)]
  cfg = tiny_config(head="flow", steps=30)
  logs = []
  pt.train_policy(eps, tmp_path, cfg, seed=1, log=lambda s, v: logs.append(v["loss"]))
  assert logs[-1] < logs[0]
  policy = pt.load_policy(tmp_path)
  a = np.asarray(policy.jitted(jnp.asarray(eps[0]["image"][:2]), jnp.asarray(eps[0]["pose"][:2])))
  assert a.shape == (2, 4, 8) and np.isfinite(a).all()
  np.testing.assert_allclose(np.linalg.norm(a[..., 3:7], axis=-1), 1.0, atol=1e-5)


def test_errors_name_the_problem(tmp_path):
  with pytest.raises(FileNotFoundError, match="no trained policy"):
    pt.load_policy(tmp_path)
  with pytest.raises(ValueError, match="image_size"):
    pm.PolicyNet(image_size=(36, 36), horizon=2, action_dim=10, encoder_channels=(8, 8, 8), rngs=nnx.Rngs(0))
  with pytest.raises(ValueError, match="policy.head"):
    pm.PolicyNet(image_size=(32, 32), horizon=2, action_dim=10, head="x", rngs=nnx.Rngs(0))


# ---------------------------------------------------------------------------------------------------
# The policy stage's training sets, on a synthetic run directory (ray-cast plane scene: the "true"
# frames of a synthesised clip are rendered exactly from its actions, the "world model" frames are
# those plus noise).


def make_synthetic_run(wd, markers=True):
  """collect/demos, synthesize/{plan.npz, shards}, filter/{filter.npz, d_virtual} of a plane-scene run
  in wd; returns (demos, plan, true_frames, wm_frames, keep)."""
  import json

  from synthetic_plane import make_camera, make_episodes, make_texture, render
  from wmdagger_jax import pipeline
  from wmdagger_jax.aggregation import corrective, rollout
  from wmdagger_jax.data import rlds
  wd = pathlib.Path(wd)
  demos = make_episodes(3, 24, size=IMG, seed=3, source="expert")
  rlds.write_episodes(str(wd / "collect" / "demos"), demos)
  plan = corrective.synthesize_plan(jax.random.key(0), demos, 6, 2, min_angle_deg=120.0, context=2, horizon=4)
  cam, tex = make_camera(IMG), make_texture(0)
  true = np.stack([render(plan["actions"][r, :, :7], cam, np.eye(4, dtype=np.float32), tex) for r in range(6)])
  noisy = np.clip(true.astype(int) + np.random.default_rng(0).integers(-20, 20, true.shape), 0, 255).astype(np.uint8)
  (wd / "synthesize").mkdir(exist_ok=True)
  np.savez(wd / "synthesize" / "plan.npz", **plan)
  rollout.write_shard(rollout.shard_path(wd / "synthesize" / "shards", 0), rows=np.arange(6), frames=noisy,
                      true_frames=true)
  sim = np.linspace(0.1, 0.9, 6)
  keep = sim > sim.mean()
  (wd / "filter").mkdir(exist_ok=True)
  np.savez(wd / "filter" / "filter.npz", similarity=sim, keep=keep)
  virtual = [rollout.virtual_episode(demos[plan["episode"][r]], plan, r, noisy[r], continuation=3,
                                     similarity=sim[r], encoder="pixels") for r in np.flatnonzero(keep)]
  rlds.write_episodes(str(wd / "filter" / "d_virtual"), virtual)
  if markers:
    for st in ("collect", "synthesize", "filter"):
      (wd / st / pipeline.MARKER).write_text(json.dumps({"summary": {"encoder": "pixels"}}))
  return demos, plan, true, noisy, keep


@pytest.fixture(scope="module")
def stage_workdir(tmp_path_factory):
  wd = tmp_path_factory.mktemp("run")
  return (wd, *make_synthetic_run(wd))


def _ctx(wd, cfg, name="policy"):
  from wmdagger_jax import metrics, pipeline
  out = wd / f"{name}.partial"
  out.mkdir(exist_ok=True)
  return pipeline.StageContext(name, cfg, wd, out, metrics.MetricLogger(wd / "logs", tensorboard=False))


def _stage_config(methods="bc,wm_dagger"):
  cfg = tiny_config(steps=20)
  cfg.synthesis.update(continuation_steps=3, shard_size=64)
  cfg.eval.methods = methods
  return cfg


def test_training_sets_of_each_method(stage_workdir):
  from wmdagger_jax.stages import policy as stage
  wd, demos, plan, true, noisy, keep = stage_workdir
  ctx = _ctx(wd, _stage_config())
  bc, f_bc = stage.training_set(ctx, "bc", demos)
  assert len(bc) == 3 and f_bc == {"demos": 3, "virtual": 0}
  wm, f_wm = stage.training_set(ctx, "wm_dagger", demos)
  assert f_wm["virtual"] == keep.sum() and all(e["source"] == "virtual" for e in wm[3:])
  nf, f_nf = stage.training_set(ctx, "wm_dagger_no_filter", demos)
  assert f_nf["virtual"] == 6  # every clip, filter bypassed
  orc, f_orc = stage.training_set(ctx, "oracle_wm", demos)
  assert f_orc["virtual"] == 6
  for r in range(6):  # the recovery frames Î_{k+1..2k}: world model's vs the simulator's own
    np.testing.assert_array_equal(nf[3 + r]["image"][:2], noisy[r, 2:])
    np.testing.assert_array_equal(orc[3 + r]["image"][:2], true[r, 2:])
    np.testing.assert_array_equal(orc[3 + r]["action"], nf[3 + r]["action"])
  # the kept clips are the filter's
  kept_clips = sorted(e["meta"]["clip"] for e in wm[3:])
  assert kept_clips == list(np.flatnonzero(keep))
  with pytest.raises(ValueError, match="unknown method"):
    stage.training_set(ctx, "nope", demos)


@pytest.mark.slow  # test_pipeline_tiny runs the stage through pipeline.run by default
def test_policy_stage_trains_each_method(stage_workdir):
  import json

  from wmdagger_jax.stages import policy as stage
  wd, demos, *_ = stage_workdir
  ctx = _ctx(wd, _stage_config("bc,wm_dagger"))
  summary = stage.run(ctx)
  assert set(summary["methods"]) == {"bc", "wm_dagger"}
  assert summary["methods"]["wm_dagger"]["virtual"] > 0 and summary["methods"]["bc"]["steps"] == 20
  assert json.loads((ctx.out_dir / "methods.json").read_text()) == json.loads(json.dumps(summary["methods"]))
  pol = pt.load_policy(ctx.out_dir / "wm_dagger")
  a = np.asarray(pol.jitted(jnp.asarray(demos[0]["image"][:2]), jnp.asarray(demos[0]["pose"][:2])))
  assert a.shape == (2, 4, 8) and np.isfinite(a).all()
  again = stage.run(ctx)  # complete methods are not retrained
  assert again["methods"]["bc"]["steps"] == 20


def test_readme_snippet_loads_and_acts(trained):
  """The README's three lines, run as written (only the folder and the observation are ours)."""
  import pathlib
  import re
  eps, out, _, _, _ = trained
  readme = (pathlib.Path(__file__).parents[1] / "README.md").read_text()
  block = re.search(r"```python\n(from wmdagger_jax.policy_training import load_policy\n.*?)```", readme, re.S).group(1)
  assert len(block.strip().splitlines()) == 3
  ep = eps[0]
  scope = {"image": ep["image"][5], "pose": ep["pose"][5], "gripper": ep["gripper"][5]}
  exec(block.replace('"runs/push/policy/wm_dagger"', repr(str(out))), scope)
  policy = pt.load_policy(out)
  assert scope["chunk"].shape == (1, policy.horizon, 8)
  np.testing.assert_allclose(np.asarray(scope["chunk"]), np.asarray(policy.jitted(ep["image"][5:6], ep["pose"][5:6])),
                             atol=1e-5)
