"""Training samples cut from episodes by one index-grid gather (the Octo way), and the action
representation of the policy.

World-model windows (the paper's f(I_{t-p:t}, a_{t-p:t+q}) -> I_{t:t+q}): a window starting at
s = t - p holds frames s .. s+p+q-1 and the actions at the same steps; only windows entirely inside
an episode are made (no padding), so an episode shorter than p + q gives no window: by default a
ValueError naming it, or it is skipped with `short="skip"`.

Policy samples: the image at t and the chunk a_{t:t+H}. Steps past the episode end repeat the last
action and have action_pad_mask False, so every step of every episode (T >= 1) gives a sample.
Actions are "absolute" ([t, rot, g] in the world frame) or "relative" (UMI: inv(T_t) @ T_target,
T_t the observed end-effector pose at t; the gripper stays absolute). rot is the 6D
representation (first two columns of R, back by Gram-Schmidt) or a quaternion with w >= 0. D is
10 (6d) or 8 (quat). `chunk_to_absolute` inverts this for execution (jit-able).
"""

from __future__ import annotations

import json
import os
from functools import partial
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from wmdagger_jax import geometry, workdir
from wmdagger_jax.data.episodes import Episode

ACTION_MODES = ("relative", "absolute")
ROTATION_REPRS = ("6d", "quat")
STATS_FILE = "action_stats.json"  # written beside the dataset; loaded with the policy checkpoint


class LazyGather:
  """rows of flat[grid]: `x[rows]` gathers only the requested samples (saves the window blow-up).
  flat [M, ...], grid int [N, ...] -> x[rows] = flat[grid[rows]]; len(x) = N."""

  def __init__(self, flat: np.ndarray, grid: np.ndarray):
    self.flat, self.grid = flat, grid
    self.shape = grid.shape + flat.shape[1:]
    self.dtype = flat.dtype

  def __len__(self) -> int:
    return self.grid.shape[0]

  def __getitem__(self, rows) -> np.ndarray:
    return self.flat[self.grid[rows]]

  def __array__(self, dtype=None, copy=None):
    out = self.flat[self.grid]
    return out if dtype is None else out.astype(dtype)


def rotation_dim(rotation_repr: str) -> int:
  return {"6d": 6, "quat": 4}[_check_choice("rotation_repr", rotation_repr, ROTATION_REPRS)]


def action_dim(rotation_repr: str) -> int:
  """D = 3 + rotation + 1."""
  return 4 + rotation_dim(rotation_repr)


def _check_choice(name, value, choices):
  if value not in choices:
    raise ValueError(f"{name} must be one of {choices}, got {value!r}")
  return value


def _flatten(episodes: Sequence[Episode]):
  """Concatenates the per-step fields; returns (flat dict, offsets [E], lengths [E])."""
  if not episodes:
    raise ValueError("no episodes given")
  shapes = {ep["image"].shape[1:] for ep in episodes}
  if len(shapes) > 1:
    raise ValueError(f"field 'image': all episodes need one image size, got {sorted(shapes)}")
  lengths = np.array([ep["image"].shape[0] for ep in episodes], np.int64)
  offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
  flat = {k: np.concatenate([np.asarray(ep[k]) for ep in episodes]) for k in ("image", "pose", "gripper", "action")}
  return flat, offsets, lengths


def wm_windows(episodes: Sequence[Episode], context: int, future: int, stride: int = 1, *,
               short: str = "error", lazy_images: bool = False) -> dict[str, Any]:
  """World-model windows of L = context + future steps.

  Returns images uint8 [N, L, H, W, 3] (a LazyGather if lazy_images), actions [N, L, 8],
  poses [N, L, 7], gripper [N, L], episode [N] (index into `episodes`), start [N] (step s = t - p of
  the first frame). Windows start at s = 0, stride, ... while s + L <= T, in episode order."""
  if context < 1 or future < 1 or stride < 1:
    raise ValueError(f"context, future and stride must be >= 1, got {context}, {future}, {stride}")
  _check_choice("short", short, ("error", "skip"))
  L = context + future
  flat, offsets, lengths = _flatten(episodes)
  if short == "error" and (lengths < L).any():
    e = int(np.argmax(lengths < L))
    raise ValueError(f"episode {e}: T = {lengths[e]} is shorter than a world-model window of "
                     f"context + future = {L} steps (drop it or pass short='skip')")
  ep_idx, starts = [], []
  for e, T in enumerate(lengths):
    s = np.arange(0, max(T - L + 1, 0), stride)
    ep_idx.append(np.full(len(s), e, np.int64))
    starts.append(s)
  ep_idx, starts = np.concatenate(ep_idx), np.concatenate(starts)
  if len(starts) == 0:
    raise ValueError(f"no episode is long enough for a window of {L} steps")
  grid = (offsets[ep_idx] + starts)[:, None] + np.arange(L)[None]  # [N, L] flat step index
  images = LazyGather(flat["image"], grid) if lazy_images else flat["image"][grid]
  return {"images": images, "actions": flat["action"][grid], "poses": flat["pose"][grid],
          "gripper": flat["gripper"][grid], "episode": ep_idx, "start": starts}


def encode_rotation(R, rotation_repr: str):
  """Rotation matrices [..., 3, 3] -> [..., 6] (first two columns) or quaternion [..., 4] (w >= 0)."""
  if _check_choice("rotation_repr", rotation_repr, ROTATION_REPRS) == "6d":
    return geometry.matrix_to_rot6d(R)
  return geometry.matrix_to_quat(R)


def decode_rotation(x, rotation_repr: str):
  """Inverse of encode_rotation: [..., 6] (Gram-Schmidt) or [..., 4] (normalised) -> [..., 3, 3]."""
  if _check_choice("rotation_repr", rotation_repr, ROTATION_REPRS) == "6d":
    return geometry.rot6d_to_matrix(x)
  return geometry.quat_to_matrix(geometry.quat_normalize(x))


def encode_actions(pose, actions, action_mode: str, rotation_repr: str):
  """Absolute actions [..., H, 8] as seen from the poses [..., 7] -> [..., H, D].

  relative: [t, rot] of inv(T_pose) @ T_action (metres, in the end-effector frame at t), g kept."""
  _check_choice("action_mode", action_mode, ACTION_MODES)
  actions = jnp.asarray(actions, jnp.float32)
  T_a = geometry.action_to_matrix(actions)  # [..., H, 4, 4]
  if action_mode == "relative":
    T0 = geometry.pose_to_matrix(jnp.asarray(pose[..., :3]), jnp.asarray(pose[..., 3:7]))
    T_a = geometry.invert_transform(T0)[..., None, :, :] @ T_a
  rot = encode_rotation(T_a[..., :3, :3], rotation_repr)
  return jnp.concatenate([T_a[..., :3, 3], rot, actions[..., 7:8]], axis=-1)


def chunk_to_absolute(pose, chunk, action_mode: str, rotation_repr: str):
  """A predicted chunk [..., H, D] at the observed pose [..., 7] -> absolute actions [..., H, 8]
  ([t, q (w >= 0), g], g clipped to [0, 1]) for execution. Pure jnp; jit-able."""
  _check_choice("action_mode", action_mode, ACTION_MODES)
  D = action_dim(rotation_repr)
  if chunk.shape[-1] != D:
    raise ValueError(f"chunk must have {D} values per action for rotation_repr={rotation_repr!r}, "
                     f"got shape {tuple(chunk.shape)}")
  chunk = jnp.asarray(chunk, jnp.float32)
  R = decode_rotation(chunk[..., 3:3 + rotation_dim(rotation_repr)], rotation_repr)
  t = chunk[..., :3]
  if action_mode == "relative":
    pose = jnp.asarray(pose, jnp.float32)
    R0 = geometry.quat_to_matrix(pose[..., 3:7])[..., None, :, :]
    t = jnp.einsum("...ij,...j->...i", R0, t) + pose[..., None, :3]
    R = R0 @ R
  q = geometry.matrix_to_quat(R)
  return jnp.concatenate([t, q, jnp.clip(chunk[..., -1:], 0.0, 1.0)], axis=-1)


@partial(jax.jit, static_argnums=(3, 4))
def _encode_samples(pose, actions, gripper, action_mode, rotation_repr):
  """(actions [N, H, D], proprio [N, D]); one compiled program instead of ~100 eager ops."""
  R = geometry.quat_to_matrix(pose[:, 3:7])
  proprio = jnp.concatenate([pose[:, :3], encode_rotation(R, rotation_repr), gripper[:, None]], -1)
  return encode_actions(pose, actions, action_mode, rotation_repr), proprio


def policy_samples(episodes: Sequence[Episode], horizon: int, *, action_mode: str = "relative",
                   rotation_repr: str = "6d", stride: int = 1, lazy_images: bool = False) -> dict[str, Any]:
  """One sample per step t = 0, stride, ... of every episode.

  Returns images uint8 [N, H_img, W_img, 3] (or LazyGather), actions float32 [N, horizon, D],
  action_pad_mask bool [N, horizon] (False past the episode end, where the last action is
  repeated), proprio float32 [N, D] (the absolute observed pose [t, rot, gripper]), episode [N],
  step [N]."""
  if horizon < 1 or stride < 1:
    raise ValueError(f"horizon and stride must be >= 1, got {horizon}, {stride}")
  flat, offsets, lengths = _flatten(episodes)
  ep_idx = np.concatenate([np.full(len(range(0, T, stride)), e, np.int64) for e, T in enumerate(lengths)])
  steps = np.concatenate([np.arange(0, T, stride) for T in lengths])
  ahead = steps[:, None] + np.arange(horizon)[None]  # [N, horizon]
  mask = ahead < lengths[ep_idx][:, None]
  grid = offsets[ep_idx][:, None] + np.minimum(ahead, lengths[ep_idx][:, None] - 1)
  rows = offsets[ep_idx] + steps
  actions, proprio = _encode_samples(flat["pose"][rows], flat["action"][grid], flat["gripper"][rows],
                                     action_mode, rotation_repr)
  images = LazyGather(flat["image"], rows) if lazy_images else flat["image"][rows]
  return {"images": images, "actions": np.asarray(actions, np.float32), "action_pad_mask": mask,
          "proprio": np.asarray(proprio, np.float32), "episode": ep_idx, "step": steps}


# ----------------------------------------------------------------------------------------------------
# Normalisation statistics


def compute_action_stats(x: np.ndarray, mask: np.ndarray | None = None, *,
                         std_floor: float = 1e-3) -> dict[str, np.ndarray]:
  """Per-dimension statistics of x [..., D] over the entries where mask [...] is True.

  std is floored at std_floor (same units as x) so that constant dimensions (a gripper always
  open) do not blow up under normalisation."""
  x = np.asarray(x, np.float64)
  flat = x.reshape(-1, x.shape[-1])
  if mask is not None:
    mask = np.asarray(mask, bool)
    if mask.shape != x.shape[:-1]:
      raise ValueError(f"mask must have shape {list(x.shape[:-1])}, got {list(mask.shape)}")
    flat = flat[mask.reshape(-1)]
  if len(flat) == 0:
    raise ValueError("no valid entries to compute statistics from")
  if not np.isfinite(flat).all():
    raise ValueError("statistics input contains NaN/inf")
  return {"mean": flat.mean(0).astype(np.float32), "std": np.maximum(flat.std(0), std_floor).astype(np.float32),
          "min": flat.min(0).astype(np.float32), "max": flat.max(0).astype(np.float32),
          "count": np.int64(len(flat))}


def policy_stats(samples: dict, *, action_mode: str, rotation_repr: str, std_floor: float = 1e-3) -> dict:
  """The statistics file's content for policy_samples(...) output."""
  return {"action": compute_action_stats(samples["actions"], samples["action_pad_mask"], std_floor=std_floor),
          "proprio": compute_action_stats(samples["proprio"], std_floor=std_floor),
          "action_mode": action_mode, "rotation_repr": rotation_repr,
          "horizon": int(samples["actions"].shape[1]), "std_floor": float(std_floor)}


def _xp(x):
  return jnp if isinstance(x, jax.Array) else np


def normalize(x, stats: dict):
  """(x - mean) / std over the last axis; numpy in -> numpy out, jax in -> jax out."""
  xp = _xp(x)
  return (x - xp.asarray(stats["mean"])) / xp.asarray(stats["std"])


def unnormalize(x, stats: dict):
  xp = _xp(x)
  return x * xp.asarray(stats["std"]) + xp.asarray(stats["mean"])


def save_stats(path: str, stats: dict) -> None:
  """Writes statistics as JSON (atomically: temp file + rename)."""
  def enc(v):
    if isinstance(v, dict):
      return {k: enc(u) for k, u in v.items()}
    return np.asarray(v).tolist() if isinstance(v, (np.ndarray, np.generic, jax.Array)) else v
  workdir.write_json(path, enc(stats), indent=1)


def load_stats(path: str) -> dict:
  """Reads save_stats' JSON back (arrays as float32); ValueError naming a missing/wrong field."""
  if not os.path.exists(path):
    raise FileNotFoundError(f"statistics file {path!r} does not exist")
  with open(path) as f:
    try:
      d = json.load(f)
    except json.JSONDecodeError as e:
      raise ValueError(f"{path}: not JSON ({e})") from None
  def dec(v, where):
    if isinstance(v, dict) and "mean" in v:
      for k in ("mean", "std"):
        if k not in v:
          raise ValueError(f"{path}: {where} lacks {k!r}")
      out = {k: (np.asarray(u, np.float32) if k != "count" else np.int64(u)) for k, u in v.items()}
      if out["mean"].shape != out["std"].shape or (out["std"] <= 0).any():
        raise ValueError(f"{path}: {where}: expected mean and std of one shape with std > 0")
      return out
    if isinstance(v, dict):
      return {k: dec(u, f"{where}.{k}") for k, u in v.items()}
    return v
  return dec(d, "stats")
