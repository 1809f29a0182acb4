"""Batched world-model rollout of corrective plans, the simulator's ground truth, and the shards.

Alignment (docs/DESIGN.md: action[t] is the target commanded after observation t). The synthesised
trajectory is
  frames   I_{m-p+1} .. I_m,  Î_1 .. Î_2k
  actions  a_{m-p+1} .. a_{m-1}, a'_1,  a'_2 .. a'_2k, a_m
where Î_j is the frame once the arm has reached a'_j, so Î_j's camera sits at a'_j. The world model is
called with the p real context frames and, per frame, the [t, q, g] of its own camera
(`rollout_actions`, world_model.condition_source = "pose", the default):
  [pose_{m-p+1}, g_{m-p+1}] .. [pose_m, g_m],  a'_1 .. a'_2k
with the Action2Image anchor the pivot pose (the last context frame's). With the older
condition_source = "action" (frame i paired with action[i], one step ahead of its image) the vectors
are the actions row above: a_{m-p+1} .. a_{m-1}, a'_1, a'_2 .. a'_2k, a_m. With 2k > q the model rolls
out autoregressively (`WorldModel.rollout`).

The clips' frames are read per (episode, pivot) pair: `episode` and `pivot` are int arrays [n]
(a Plan's `episode[rows]`, `pivot[rows]`), the synthesised actions [n, 2k, 8] (its `actions[rows]`).
D_virtual, made of the recovery phases, is aggregation/virtual.py.
"""

from __future__ import annotations

import pathlib
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils

from wmdagger_jax import parallel, workdir
from wmdagger_jax.models.world_model import CONDITION_SOURCES, frame_actions


def rollout_actions(episodes: Sequence[dict], episode, pivot, actions, context: int,
                    condition_source: str = "pose") -> np.ndarray:
  """[n, p + 2k, 8] per-frame world-model vectors of the clips at (episode [n], pivot [n]) with the
  synthesised actions [n, 2k, 8] (see the module docstring)."""
  if condition_source not in CONDITION_SOURCES:
    raise ValueError(f"condition_source={condition_source!r}; expected one of {CONDITION_SOURCES}")
  out = []
  for e, m, syn in zip(np.asarray(episode), np.asarray(pivot), np.asarray(actions)):
    ep, m = episodes[e], int(m)
    if condition_source == "pose":  # the context frames' own vectors, then Î_1..Î_2k at a'_1..a'_2k
      sl = slice(m - context + 1, m + 1)
      out.append(np.concatenate([frame_actions(ep["pose"][sl], ep["gripper"][sl], None, "pose"), syn], axis=0))
    else:
      a = np.asarray(ep["action"], np.float32)
      out.append(np.concatenate([a[m - context + 1:m], syn, a[m:m + 1]], axis=0))
  return np.stack(out).astype(np.float32)


def context_frames(episodes: Sequence[dict], episode, pivot, context: int) -> np.ndarray:
  """uint8 [n, p, H, W, 3]: I_{m-p+1} .. I_m of each (episode, pivot m)."""
  return np.stack([np.asarray(episodes[e]["image"][int(m) - context + 1:int(m) + 1])
                   for e, m in zip(np.asarray(episode), np.asarray(pivot))])


def real_frames(episodes: Sequence[dict], episode, pivot) -> np.ndarray:
  """uint8 [n, H, W, 3]: the real frame I_m of each (episode, pivot m) (the filter's reference)."""
  return np.stack([np.asarray(episodes[e]["image"][int(m)]) for e, m in zip(np.asarray(episode), np.asarray(pivot))])


class BatchedRollout:
  """`__call__(context [n,p,H,W,3] uint8, actions [n,p+2k,8], rng) -> uint8 [n, 2k, H, W, 3]`.

  Each call runs ceil(n / batch_size) jitted world-model rollouts of exactly `batch_size` clips (the
  last batch padded by repetition, so one compilation), the batch split over every device of `mesh`
  (parameters, camera and hand_eye replicated)."""

  def __init__(self, world_model, params, camera, hand_eye, *, batch_size: int, num_steps: int, sampler: str,
               mesh=None, guidance: float = 1.0):
    self.mesh = mesh or parallel.make_mesh()
    parallel.check_divisible(batch_size, self.mesh, "synthesis.batch_size")
    rep = parallel.replicated(self.mesh)
    self.wm = world_model
    self.params = jax.device_put(params, rep)
    self.camera = jax.device_put(camera, rep)
    self.hand_eye = jax.device_put(jnp.asarray(hand_eye, jnp.float32), rep)
    self.batch_size, self.num_steps, self.sampler, self.guidance = batch_size, num_steps, sampler, guidance

  def __call__(self, context, actions, rng) -> np.ndarray:
    n, b = len(context), self.batch_size
    nproc, pid = jax.process_count(), jax.process_index()
    local = b // nproc  # multi-host: each process feeds its slice of every global batch
    pending = []
    for i in range(0, n, b):  # dispatch every batch first; fetch afterwards (no host sync in the loop)
      ctx, act = context[i:i + b], actions[i:i + b]
      pad = b - len(ctx)
      if pad:
        ctx = np.concatenate([ctx, np.repeat(ctx[-1:], pad, 0)])
        act = np.concatenate([act, np.repeat(act[-1:], pad, 0)])
      sl = slice(pid * local, (pid + 1) * local) if nproc > 1 else slice(None)
      batch = parallel.shard_batch({"context": np.asarray(ctx[sl]), "actions": np.asarray(act[sl], np.float32)},
                                   self.mesh)
      frames = self.wm.rollout(self.params, batch["context"], batch["actions"], self.camera, self.hand_eye,
                               jax.random.fold_in(rng, i), num_steps=self.num_steps, sampler=self.sampler,
                               guidance=self.guidance)
      pending.append((frames, b - pad))
    out = []
    for frames, keep in pending:
      if nproc > 1:
        frames = multihost_utils.process_allgather(frames, tiled=True)
      out.append(np.asarray(jax.device_get(frames))[:keep])
    return np.concatenate(out)


# ------------------------------------------------------------------------------------ sim ground truth


def has_sim_state(episodes: Sequence[dict]) -> bool:
  return all("sim_state" in ep and ep["sim_state"] for ep in episodes)


def sim_states_at(episodes: Sequence[dict], episode, pivot) -> dict:
  """{name: [n, ...]} the saved simulator state of each (episode, pivot m) at step m."""
  episode, pivot = np.asarray(episode), np.asarray(pivot)
  keys = episodes[episode[0]]["sim_state"].keys()
  return {k: np.stack([np.asarray(episodes[e]["sim_state"][k][int(m)]) for e, m in zip(episode, pivot)])
          for k in keys}


def make_replay(env, batch_size: int):
  """`replay(sim_states {name: [n,...]}, actions [n, 2k, 8]) -> uint8 [n, 2k, H, W, 3]`: the true frames
  after each synthesised action, `env.replay_from` vmapped and jitted over batches of batch_size."""
  fn = jax.jit(jax.vmap(lambda s, a: env.replay_from(s, a)["image"]))

  def replay(sim_states, actions):
    n, out = len(actions), []
    for i in range(0, n, batch_size):
      s = {k: v[i:i + batch_size] for k, v in sim_states.items()}
      a = actions[i:i + batch_size]
      pad = batch_size - len(a)
      if pad:
        s = {k: np.concatenate([v, np.repeat(v[-1:], pad, 0)]) for k, v in s.items()}
        a = np.concatenate([a, np.repeat(a[-1:], pad, 0)])
      out.append(np.asarray(fn(s, jnp.asarray(a, jnp.float32)))[:batch_size - pad])
    return np.concatenate(out)

  return replay


def psnr(pred, true, rows: int = 64) -> np.ndarray:
  """PSNR (dB) of uint8 frames [..., H, W, 3] -> [...] (peak 255; identical frames -> 100 dB); the
  leading shapes broadcast (e.g. a copy of I_m against every frame of a clip).

  The squared errors are summed exactly in integers, `rows` frames at a time: the same mean squared
  error as float64 arithmetic over the whole array (every partial sum of squared uint8 differences is
  an integer below 2**53), without its 16 bytes a pixel of temporaries (2.4 GB for the gpu config's
  1500 clips x 16 frames: 6.0 s against 0.24 s on 2 CPU cores, BENCHMARKS.md)."""
  pred, true = np.asarray(pred), np.asarray(true)
  shape = np.broadcast_shapes(pred.shape, true.shape)
  lead, pixels = shape[:-3], int(np.prod(shape[-3:]))
  p = np.broadcast_to(pred, shape).reshape((-1,) + shape[-3:])
  t = np.broadcast_to(true, shape).reshape((-1,) + shape[-3:])
  sse = np.empty(len(p), np.int64)
  for i in range(0, len(p), rows):
    d = p[i:i + rows].astype(np.int32) - t[i:i + rows]
    sse[i:i + rows] = (d * d).reshape(len(d), -1).sum(axis=1, dtype=np.int64)
  mse = (sse / pixels).reshape(lead)
  return np.where(mse > 0, 10.0 * np.log10(255.0 ** 2 / np.maximum(mse, 1e-12)), 100.0)


# ------------------------------------------------------------------------------------------- shards


def shard_path(root, index: int) -> pathlib.Path:
  return pathlib.Path(root) / f"shard_{index:05d}.npz"


def write_shard(path, **arrays) -> None:
  """One shard (atomic: a shard on disk is always complete): rows [S], frames [S, 2k, H, W, 3] uint8,
  and true_frames (same shape) when the simulator replayed the clips."""
  workdir.write_npz(path, **arrays)


def read_shards(root, num_shards: int) -> dict[str, np.ndarray]:
  """Concatenates shards 0..num_shards-1; FileNotFoundError naming the first missing one."""
  parts = []
  for i in range(num_shards):
    p = shard_path(root, i)
    if not p.exists():
      raise FileNotFoundError(f"synthesis shard {p} is missing: re-run the synthesize stage")
    with np.load(p) as z:
      parts.append({k: z[k] for k in z.files})
  return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
