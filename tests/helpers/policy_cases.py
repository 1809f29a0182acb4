"""Synthetic policy-training cases shared by tests/training and tests/stages: an expert episode whose
image encodes the step, the tiny config shrunk further for them, and a synthetic run directory
(ray-cast plane scene: the "true" frames of a synthesised clip are rendered exactly from its
actions, the "world model" frames are those plus noise)."""

import json
import pathlib

import jax
import numpy as np
from synthetic_plane import make_camera, make_episodes, make_texture, render

from wmdagger_jax import config as wm_config
from wmdagger_jax import geometry, pipeline
from wmdagger_jax.aggregation import corrective, rollout, virtual
from wmdagger_jax.data import rlds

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
  c = wm_config.base_config(variant="tiny")
  c.sim.image_size = (IMG, IMG)
  c.policy.update(horizon=4, execute_steps=2, head=head, encoder_channels=(8, 16), hidden_size=64, steps=steps,
                  batch_size=16, warmup_steps=5, learning_rate=3e-3, augment_shift=0, color_jitter=0.0,
                  ema_decay=0.0, checkpoint_every=1000)
  c.run.log_every = 10
  return c


def make_synthetic_run(wd, markers=True):
  """collect/demos, synthesize/{plan.npz, shards}, filter/{filter.npz, d_virtual} of a plane-scene run
  in wd; returns (demos, plan, true_frames, wm_frames, keep)."""
  wd = pathlib.Path(wd)
  demos = make_episodes(3, 24, size=IMG, seed=3, source="expert")
  rlds.write_episodes(str(wd / "collect" / "demos"), demos)
  plan = corrective.synthesize_plan(jax.random.key(0), demos, 6, 2, min_angle_deg=120.0, context=2, horizon=4)
  cam, tex = make_camera(IMG), make_texture(0)
  true = np.stack([render(plan.actions[r, :, :7], cam, np.eye(4, dtype=np.float32), tex) for r in range(6)])
  noisy = np.clip(true.astype(int) + np.random.default_rng(0).integers(-20, 20, true.shape), 0, 255).astype(np.uint8)
  (wd / "synthesize").mkdir(exist_ok=True)
  plan.save(wd / "synthesize" / "plan.npz")
  rollout.write_shard(rollout.shard_path(wd / "synthesize" / "shards", 0), rows=np.arange(6), frames=noisy,
                      true_frames=true)
  sim = np.linspace(0.1, 0.9, 6)
  keep = sim > sim.mean()
  (wd / "filter").mkdir(exist_ok=True)
  np.savez(wd / "filter" / "filter.npz", similarity=sim, keep=keep)
  kept = virtual.virtual_episodes(demos, plan, noisy, np.flatnonzero(keep), continuation=3, similarity=sim,
                                  encoder="pixels")
  rlds.write_episodes(str(wd / "filter" / "d_virtual"), kept)
  if markers:
    for st in ("collect", "synthesize", "filter"):
      (wd / st / pipeline.MARKER).write_text(json.dumps({"summary": {"encoder": "pixels"}}))
  return demos, plan, true, noisy, keep
