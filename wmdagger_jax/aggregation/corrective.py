"""Corrective action synthesis (paper: "Corrective Action Synthesis Module").

For an expert episode and a pivot step m, a unit direction v_d is drawn whose angle to the expert's next
motion is at least `min_angle_deg` (the paper: 120 deg, so the recovery direction -v_d stays within
60 deg of the expert's direction; 0 deg = the "w/o Dir." ablation). The synthesised actions a'_{1:2k}
are a deviation phase (k steps along v_d from the pose at m, orientation and gripper held) and a
recovery phase (k steps back along -v_d) whose last action is exactly the pose at m.

Conventions (docs/DESIGN.md): an action is [t(3), q(4) wxyz, g(1)], world frame, metres; `action[t]` is the
target that follows observation t. Here:
  - the pose at m is `pivot_action = [pose[m], gripper[m]]` (the state, not the command);
  - the expert's next motion is the translation of action[m+1] relative to the pose at m,
    `action[m+1, :3] - pose[m, :3]` (metres);
  - the step length is the mean distance between consecutive commanded positions over the task data
    (`mean_step_length`), the displacement every synthesised action makes.

Workspace: with a box `workspace = (lo [3], hi [3])` (the sim's reachable TCP positions, see
`sim.env.Env.workspace`), a clip's deviation must stay inside it — otherwise the simulator clips the
commanded pose while the world model renders the unclipped one, and the labels point at unreachable
poses. `feasible_directions` draws `candidates` directions per clip on the cap at once and keeps the
first whose furthest point t_m + k s v_d is inside the box: that is an exact draw from the cap
restricted to the feasible directions (the first success of i.i.d. draws), with a fixed amount of work
and no loop. A clip with no feasible candidate (a pivot in a corner) keeps its first candidate and
shortens its step so that the deviation ends on the box (`step_scale` < 1 in the plan).

Everything here is pure jnp and vmaps; `synthesize_plan` draws the whole plan of N clips at once.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from wmdagger_jax import geometry, workdir

_EPS = 1e-9


@dataclasses.dataclass(frozen=True)
class Plan:
  """The N synthesised clips of a synthesis (synthesize/plan.npz), row r = clip r:

    episode [N] int32        index of the clip's expert episode (in the expert demos' order)
    pivot [N] int32          the step m the clip deviates from
    direction [N, 3]         unit deviation direction v_d (world frame)
    next_motion [N, 3]       the expert's next motion at m, metres
    pivot_action [N, 8]      the pose at m as an action [t, q wxyz, g]
    actions [N, 2k, 8]       a'_1 .. a'_2k (k deviation steps, then k recovery steps)
    rotation_axis [N, 3]     unit axis of the optional rotational deviation
    deviation_scale [N]      the step scale drawn in [synthesis.deviation_scale_min, 1]
    step_scale [N]           deviation_scale, times < 1 where the workspace forced a shorter clip
    step_length []           metres per synthesised action (the mean expert step)
    min_angle_deg []         the direction constraint the plan was drawn with
  """

  episode: np.ndarray
  pivot: np.ndarray
  direction: np.ndarray
  next_motion: np.ndarray
  pivot_action: np.ndarray
  actions: np.ndarray
  rotation_axis: np.ndarray
  step_scale: np.ndarray
  deviation_scale: np.ndarray
  step_length: np.ndarray
  min_angle_deg: np.ndarray

  def __len__(self) -> int:
    return len(self.pivot)

  def take(self, rows) -> "Plan":
    """The plan of the clips at rows (indices into this plan, in that order); the scalar fields as they are."""
    rows = np.asarray(rows, np.int64)
    return Plan(**{f.name: (np.asarray(getattr(self, f.name))[rows] if np.ndim(getattr(self, f.name))
                            else getattr(self, f.name)) for f in dataclasses.fields(self)})

  @property
  def deviation_steps(self) -> int:
    """k: the deviation (and recovery) steps of every clip."""
    return self.actions.shape[1] // 2

  def save(self, path) -> pathlib.Path:
    """plan.npz (atomic), one array per field."""
    return workdir.write_npz(path, **{f.name: getattr(self, f.name) for f in dataclasses.fields(self)})

  @classmethod
  def load(cls, path) -> "Plan":
    """A saved plan. Plans saved before a field existed get its neutral value: rotation_axis zeros
    (no rotational deviation was drawn), step_scale and deviation_scale ones (every clip the full k
    steps), min_angle_deg NaN (not recorded)."""
    with np.load(path) as z:
      d = {k: z[k] for k in z.files}
    n = len(d["pivot"])
    d.setdefault("rotation_axis", np.zeros((n, 3), np.float32))
    d.setdefault("deviation_scale", np.ones(n, np.float32))
    d.setdefault("step_scale", np.asarray(d["deviation_scale"], np.float32))
    d.setdefault("min_angle_deg", np.float32(np.nan))
    names = {f.name for f in dataclasses.fields(cls)}
    missing = names - set(d)
    if missing:
      raise ValueError(f"{path} is not a synthesis plan: it lacks {sorted(missing)}")
    return cls(**{k: v for k, v in d.items() if k in names})


def _orthonormal_frame(u: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Two unit vectors e1, e2 with (e1, e2, u) orthonormal. u: unit [..., 3]."""
  # Helper axis: the world axis least aligned with u (never parallel to it).
  idx = jnp.argmin(jnp.abs(u), axis=-1)
  helper = jax.nn.one_hot(idx, 3, dtype=u.dtype)
  e1 = jnp.cross(u, helper)
  e1 = e1 / jnp.linalg.norm(e1, axis=-1, keepdims=True)
  e2 = jnp.cross(u, e1)
  return e1, e2


def sample_deviation_directions(rng: jax.Array, next_motion: jax.Array, min_angle_deg: float) -> jax.Array:
  """Unit directions uniform on the cap {v : angle(v, next_motion) >= min_angle_deg}, no rejection.

  next_motion: [B, 3] (any length; metres). Returns unit [B, 3].
  By Archimedes' hat-box theorem the height along an axis of a uniform point on the unit sphere is
  uniform, so c = cos(angle(v, m)) is drawn uniform in [-1, cos(min_angle)], the azimuth uniform in
  [0, 2 pi), and v = c m + sqrt(1 - c^2) (cos(phi) e1 + sin(phi) e2) with (e1, e2, m) orthonormal.
  A zero next_motion (|m| < 1e-9, the expert pauses) has no direction to avoid: v is then uniform on
  the whole sphere (drawn the same way about a random axis). min_angle_deg = 0 gives the whole sphere.
  """
  next_motion = jnp.asarray(next_motion, jnp.float32)
  if next_motion.ndim != 2 or next_motion.shape[-1] != 3:
    raise ValueError(f"next_motion must have shape [B, 3], got {next_motion.shape}")
  if not 0.0 <= float(min_angle_deg) <= 180.0:
    raise ValueError(f"min_angle_deg must be in [0, 180], got {min_angle_deg}")
  b = next_motion.shape[0]
  k_axis, k_c, k_phi = jax.random.split(rng, 3)
  norm = jnp.linalg.norm(next_motion, axis=-1, keepdims=True)
  moving = norm > _EPS
  rand_axis = jax.random.normal(k_axis, (b, 3))
  rand_axis = rand_axis / jnp.linalg.norm(rand_axis, axis=-1, keepdims=True)
  axis = jnp.where(moving, next_motion / jnp.maximum(norm, _EPS), rand_axis)
  c_max = jnp.where(moving[:, 0], jnp.cos(jnp.deg2rad(jnp.float32(min_angle_deg))), 1.0)
  u = jax.random.uniform(k_c, (b,))
  c = -1.0 + u * (c_max + 1.0)  # [B] uniform in [-1, c_max]
  c = jnp.clip(c, -1.0, c_max)
  phi = jax.random.uniform(k_phi, (b,), maxval=2.0 * jnp.pi)
  e1, e2 = _orthonormal_frame(axis)
  s = jnp.sqrt(jnp.maximum(1.0 - c * c, 0.0))[:, None]
  v = c[:, None] * axis + s * (jnp.cos(phi)[:, None] * e1 + jnp.sin(phi)[:, None] * e2)
  return v / jnp.linalg.norm(v, axis=-1, keepdims=True)


def feasible_directions(rng: jax.Array, next_motion: jax.Array, pivot_t: jax.Array, reach,
                        min_angle_deg: float, workspace, candidates: int = 32):
  """Directions on the cap (`sample_deviation_directions`) whose deviation end pivot_t + reach v stays in
  the box (module docstring). next_motion, pivot_t: [B, 3]; reach: k * step_length (metres), a scalar
  or one per clip [B];
  workspace: (lo [3], hi [3]), widened per clip to hold its pivot (an observed pose may sit a hair
  outside the commanded box). Returns (unit [B, 3], step_scale [B] in [0, 1]: 1 where a feasible
  candidate exists, else the fraction of `reach` that ends on the box along the first candidate)."""
  next_motion = jnp.asarray(next_motion, jnp.float32)
  pivot_t = jnp.asarray(pivot_t, jnp.float32)
  lo, hi = (jnp.asarray(x, jnp.float32) for x in workspace)
  lo, hi = jnp.minimum(lo, pivot_t), jnp.maximum(hi, pivot_t)  # [B, 3]
  b = next_motion.shape[0]
  reach = jnp.broadcast_to(jnp.asarray(reach, jnp.float32), (b,))[:, None]  # [B, 1]
  v = sample_deviation_directions(rng, jnp.repeat(next_motion, candidates, axis=0), min_angle_deg)
  v = v.reshape(b, candidates, 3)
  end = pivot_t[:, None] + reach[:, None] * v
  ok = jnp.all((end >= lo[:, None]) & (end <= hi[:, None]), axis=-1)  # [B, C]
  first = jnp.argmax(ok, axis=1)
  any_ok = ok.any(axis=1)
  chosen = jnp.where(any_ok[:, None], v[jnp.arange(b), first], v[:, 0])
  # Largest s in [0, 1] with pivot_t + s reach v inside the box, per axis (the pivot itself is inside).
  room = jnp.where(chosen > 0, hi - pivot_t, jnp.where(chosen < 0, lo - pivot_t, jnp.inf))
  with_room = jnp.where(chosen != 0, room / (reach * chosen), jnp.inf)  # reach [B, 1] against chosen [B, 3]
  scale = jnp.clip(jnp.min(with_room, axis=-1), 0.0, 1.0)
  return chosen, jnp.where(any_ok, 1.0, scale)


def recovery_actions(pivot_action: jax.Array, direction: jax.Array, step_length: float, k: int, *,
                     rotation_axis: jax.Array | None = None, rotation_deg: float = 0.0) -> jax.Array:
  """The 2k synthesised actions a'_{1:2k}: deviation along `direction`, then back along -direction.

  pivot_action: [8] the pose at m ([t, q wxyz, g]); direction: unit [3]; step_length: metres per
  action; k: steps per phase (static). Returns [2k, 8]:
    a'_j     = t_m + j s v_d        (j = 1..k, deviation phase),
    a'_{k+j} = t_m + (k - j) s v_d  (j = 1..k, recovery phase; a'_{2k} is exactly the pivot action),
  orientation and gripper held at the pivot's. With rotation_deg > 0 and a unit `rotation_axis` [3]
  (world frame), the orientation also deviates: q_j = R(axis, theta_j) q_m with theta growing linearly
  to rotation_deg at j = k and back to 0 at 2k (off by default: the paper deviates in translation).
  """
  if k < 1:
    raise ValueError(f"k (synthesis.deviation_steps) must be >= 1, got {k}")
  pivot_action = jnp.asarray(pivot_action, jnp.float32)
  direction = jnp.asarray(direction, jnp.float32)
  j = jnp.arange(1, 2 * k + 1, dtype=jnp.float32)
  dist = jnp.where(j <= k, j, 2 * k - j) * step_length  # [2k] metres from the pivot
  t = pivot_action[:3] + dist[:, None] * direction
  q = jnp.broadcast_to(pivot_action[3:7], (2 * k, 4))
  if rotation_deg:
    if rotation_axis is None:
      raise ValueError("rotation_deg > 0 needs a rotation_axis")
    theta = jnp.deg2rad(rotation_deg) * dist / (k * step_length + _EPS)  # [2k] radians
    dq = geometry.axis_angle_to_quat(theta[:, None] * jnp.asarray(rotation_axis, jnp.float32))
    q = geometry.quat_normalize(geometry.quat_multiply(dq, q))
  g = jnp.broadcast_to(pivot_action[7:8], (2 * k, 1))
  out = jnp.concatenate([t, q, g], axis=-1)
  return out.at[-1].set(pivot_action)  # exactly the pose at m (no rounding from 0 * s * v)


def mean_step_length(episodes: Sequence[dict]) -> float:
  """Mean distance (metres) between consecutive commanded positions, action[t+1, :3] - action[t, :3],
  over every step of every episode (the paper's "average action displacement across Task Data")."""
  total, count = 0.0, 0
  for i, ep in enumerate(episodes):
    a = np.asarray(ep["action"], np.float64)
    if a.ndim != 2 or a.shape[-1] != 8:
      raise ValueError(f"episode {i}: action must have shape [T, 8], got {a.shape}")
    d = np.linalg.norm(np.diff(a[:, :3], axis=0), axis=-1)
    total += float(d.sum())
    count += d.size
  if count == 0 or total <= 0.0:
    raise ValueError("mean_step_length: the task data has no motion (every episode is a single step or "
                     "stands still), so there is no step length for corrective actions")
  return total / count


def pivot_range(length: int, context: int, horizon: int) -> tuple[int, int]:
  """Inclusive range [lo, hi] of pivots m in an episode of `length` steps: the context frames
  m-context+1..m exist (lo = context - 1) and so do the `horizon` steps after m (hi = length-1-horizon)."""
  return context - 1, length - 1 - horizon


def sample_pivots(rng: jax.Array, episode_lengths: Sequence[int], n: int, context: int,
                  horizon: int) -> tuple[jax.Array, jax.Array]:
  """n (episode, pivot) pairs, uniform over every valid pair of every episode, with replacement.

  episode_lengths: [E] steps per episode; context: frames needed up to and including m (>= 1);
  horizon: steps needed after m (>= 1: the next motion uses action[m+1]). Returns (episode [n] int32,
  pivot [n] int32). Raises ValueError when no episode is long enough.
  """
  if context < 1 or horizon < 1:
    raise ValueError(f"sample_pivots needs context >= 1 and horizon >= 1, got {context}, {horizon}")
  lengths = np.asarray(episode_lengths, np.int64)
  lo, hi = pivot_range(lengths, context, horizon)
  counts = np.maximum(hi - lo + 1, 0)
  if counts.sum() == 0:
    raise ValueError(f"no episode is long enough for a pivot: lengths {lengths.tolist()}, need at least "
                     f"context + horizon = {context + horizon} steps")
  cum = jnp.asarray(np.cumsum(counts))
  flat = jax.random.randint(rng, (n,), 0, int(counts.sum()))
  ep = jnp.searchsorted(cum, flat, side="right").astype(jnp.int32)
  start = jnp.asarray(np.concatenate([[0], np.cumsum(counts)[:-1]]))
  pivot = (flat - start[ep] + context - 1).astype(jnp.int32)
  return ep, pivot


def next_motions(episodes: Sequence[dict], episode_idx, pivot) -> np.ndarray:
  """[N, 3] action[m+1, :3] - pose[m, :3] (metres) for each (episode, pivot)."""
  ei, pv = np.asarray(episode_idx), np.asarray(pivot)
  return np.stack([np.asarray(episodes[e]["action"][m + 1, :3], np.float32)
                   - np.asarray(episodes[e]["pose"][m, :3], np.float32) for e, m in zip(ei, pv)])


def pivot_actions(episodes: Sequence[dict], episode_idx, pivot) -> np.ndarray:
  """[N, 8] the pose at m as an action: [pose[m] (t, q), gripper[m]]."""
  return np.stack([np.concatenate([np.asarray(episodes[e]["pose"][m], np.float32),
                                   np.asarray(episodes[e]["gripper"][m], np.float32)[None]])
                   for e, m in zip(np.asarray(episode_idx), np.asarray(pivot))])


def synthesize_plan(rng: jax.Array, episodes: Sequence[dict], n: int, k: int, *, min_angle_deg: float,
                    context: int, horizon: int, step_length: float | None = None,
                    rotation_deg: float = 0.0, workspace=None, scale_min: float = 1.0) -> Plan:
  """The Plan of n synthesised clips over the expert `episodes`.

  context / horizon: see `sample_pivots` (horizon >= 1 steps must follow m). step_length: metres per
  action, default `mean_step_length(episodes)`. workspace: None or (lo [3], hi [3]) metres, the box
  every deviation stays in (module docstring). scale_min: each clip's steps are step_length times a
  scale drawn uniform in [scale_min, 1] (1, the paper: every clip deviates k full steps, k * s away;
  below 1, a mix of deviation sizes, denser near the expert's path). Fields: `Plan`.
  """
  if n < 1:
    raise ValueError(f"synthesis.num_samples must be >= 1, got {n}")
  if not 0.0 < scale_min <= 1.0:
    raise ValueError(f"synthesis.deviation_scale_min={scale_min} must be in (0, 1]")
  if step_length is None:
    step_length = mean_step_length(episodes)
  k_piv, k_dir, k_rot = jax.random.split(rng, 3)
  # drawn from its own key only when used, so scale_min = 1 keeps every other draw of the plan as before
  size = (jnp.ones((n,), jnp.float32) if scale_min >= 1.0 else
          jax.random.uniform(jax.random.fold_in(rng, 4), (n,), minval=scale_min, maxval=1.0))
  ep, pv = sample_pivots(k_piv, [len(e["action"]) for e in episodes], n, context, horizon)
  motion = next_motions(episodes, ep, pv)
  pivots = jnp.asarray(pivot_actions(episodes, ep, pv))
  if workspace is None:
    direction = sample_deviation_directions(k_dir, jnp.asarray(motion), min_angle_deg)
    scale = size
  else:
    lo, hi = (np.asarray(x, np.float32).reshape(3) for x in workspace)
    if not (lo < hi).all():
      raise ValueError(f"workspace lo {lo.tolist()} must be below hi {hi.tolist()} on every axis")
    direction, box = feasible_directions(k_dir, jnp.asarray(motion), pivots[:, :3], k * step_length * size,
                                         min_angle_deg, (lo, hi))
    scale = size * box
  rot_axis = jax.random.normal(k_rot, (n, 3))
  rot_axis = rot_axis / jnp.linalg.norm(rot_axis, axis=-1, keepdims=True)
  build = jax.vmap(lambda p, d, s, ax: recovery_actions(p, d, s * step_length, k, rotation_axis=ax,
                                                        rotation_deg=rotation_deg))
  actions = build(pivots, direction, scale, rot_axis)
  return Plan(episode=np.asarray(ep), pivot=np.asarray(pv), direction=np.asarray(direction),
              next_motion=motion, pivot_action=np.asarray(pivots), actions=np.asarray(actions),
              rotation_axis=np.asarray(rot_axis), step_scale=np.asarray(scale, np.float32),
              deviation_scale=np.asarray(size, np.float32),
              step_length=np.float32(step_length), min_angle_deg=np.float32(min_angle_deg))
