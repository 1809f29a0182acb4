"""Scripted-expert and play rollouts as jitted, vmapped programs, and their conversion to episodes.

`rollout(env, rng, num_envs, num_steps, controller)` runs `num_envs` envs for `num_steps` control
steps with a controller (the task's expert, `play.play_controller`, or a replay of fixed actions) and
records, per step t, the observation *before* action t, action t and the sim state before action t
(so `env.replay_from(sim_state[t], action[t:])` reproduces the episode from step t exactly).
`to_episodes` cuts each trajectory after its first success (plus `tail` steps) and builds the
project's episode dicts (docs/DESIGN.md).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from wmdagger_jax import geometry
from wmdagger_jax.sim import rollout as sim_rollout

CPU_MAX_BATCH = 8  # see safe_batch


def safe_batch(n: int) -> int:
  """Envs per jitted call: n, but at most CPU_MAX_BATCH on the CPU backend, where larger scans of
  vmapped MJX steps + render deadlocked XLA:CPU's thread pool (BENCHMARKS.md). GPU backends are not
  capped."""
  return min(n, CPU_MAX_BATCH) if jax.default_backend() == "cpu" else n


def expert_controller(env, noise: dict):
  """(init(rng, state) -> cstate, act(state, cstate) -> (action [8], cstate)) of the task's expert.
  noise: {"waypoint": metres, "timing": relative jitter}."""
  task = env.task
  return (lambda rng, s: task.expert_init(env, rng, s, noise),
          lambda s, c: task.expert_act(env, s, c))


def replay_controller(actions):
  """Controller that plays fixed actions [T, 8] (per env: vmapped over a batch [B, T, 8])."""
  def init(rng, s):
    return {"t": jnp.zeros((), jnp.int32), "actions": actions}

  def act(s, c):
    a = c["actions"][jnp.minimum(c["t"], c["actions"].shape[0] - 1)]
    return a, dict(c, t=c["t"] + 1)
  return init, act


def _sim_state_f32(env, state) -> dict:
  return {k: jnp.asarray(v, jnp.float32) for k, v in env.sim_state(state).items()}


def rollout_fn(env, controller, num_steps: int, *, perturb: float = 0.0) -> Callable:
  """jit(fn(rngs [B], arg) -> trajectory): `sim.rollout.closed_loop` of one env (one plan of
  num_steps steps: the controller decides every step), vmapped over the envs; `controller(arg) -> (init, act)` (one env, e.g.
  `lambda _: expert_controller(env, noise)` or `replay_controller`).

  The returned function takes per-env keys [B] and an optional per-env controller argument tree
  (e.g. replayed actions [B, T, 8]) and returns {"image" uint8 [B, T, H, W, 3] (if rendering),
  "pose" [B, T, 7], "gripper" [B, T], "action" [B, T, 8], "success" bool [B, T] (after action t),
  "sim_state" {name: [B, T, ...]}}. perturb > 0 moves the task objects by that many metres after
  reset (`task.perturb`), to test open-loop replay under small deviations.
  """
  def one(rng, arg):
    k_reset, k_ctrl, k_pert = jax.random.split(rng, 3)
    s = env.reset(k_reset)
    if perturb > 0:
      d = env.task.perturb(env, k_pert, s.data, s.info["task"], perturb)
      s = env.state_from_sim(dict(env.sim_state(s.replace(data=d)), step=jnp.zeros(())))
    init, act = controller(arg)

    def record_act(s, c, _chunk, _j, _t):
      a, c = act(s, c)
      rec = {"pose": s.obs["pose"], "gripper": s.obs["gripper"], "action": a, "sim_state": _sim_state_f32(env, s)}
      if env.do_render:
        rec["image"] = s.obs["image"]
      return a, c, rec

    def after(s, new, c, t):
      return new, c, {"success": new.info["success"]}

    _, _, recs = sim_rollout.closed_loop(env.step, s, init(k_ctrl, s), act=record_act, after=after, num_plans=1,
                                         steps_per_plan=num_steps)
    return jax.tree.map(lambda x: x[0], recs)  # one plan: [1, T, ...] -> [T, ...]

  return jax.jit(jax.vmap(one))


def batch_keys(rng, num_envs: int, key_batch: int) -> jax.Array:
  """Keys [num_envs] in batches of key_batch: env i of batch b = i // key_batch gets
  split(fold_in(rng, b), key_batch)[i % key_batch]."""
  return jnp.concatenate([jax.random.split(jax.random.fold_in(rng, b), key_batch)[:min(key_batch, num_envs - start)]
                          for b, start in enumerate(range(0, num_envs, key_batch))])


def run_keys(fn, keys, batch_size: int, arg=None) -> dict:
  """Calls a `rollout_fn` on keys [N] (and the per-env arg tree) in batches of batch_size, the last
  padded with copies of its last env; numpy out [N, ...]."""
  outs = []
  for start in range(0, len(keys), batch_size):
    n = min(batch_size, len(keys) - start)
    k = keys[start:start + n]
    k = jnp.concatenate([k, jnp.repeat(k[-1:], batch_size - n, 0)]) if n < batch_size else k
    a = None if arg is None else jax.tree.map(lambda x: _pad(x[start:start + n], batch_size), arg)
    outs.append(jax.tree.map(lambda x: np.asarray(x)[:n], fn(k, a)))
  return jax.tree.map(lambda *xs: np.concatenate(xs), *outs)


def run_batches(fn, rng, num_envs: int, batch_size: int, arg=None) -> dict:
  """Calls a `rollout_fn` over ceil(num_envs / batch_size) batches (keys `batch_keys`); numpy out."""
  return run_keys(fn, batch_keys(rng, num_envs, batch_size), batch_size, arg)


def _pad(x, n):
  x = np.asarray(x)
  return np.concatenate([x, np.repeat(x[-1:], n - len(x), 0)]) if len(x) < n else x


def first_success(success) -> np.ndarray:
  """int [B]: index of the first True per row of bool [B, T], or -1."""
  success = np.asarray(success, bool)
  idx = np.argmax(success, axis=1)
  return np.where(success.any(axis=1), idx, -1)


def to_episodes(env, traj: dict, *, source: str, tail: int = 3, only_success: bool = True,
                meta: dict | None = None) -> list[dict]:
  """Episodes (docs/DESIGN.md) from a numpy trajectory batch. Expert episodes end `tail` steps after the
  first success (action t = step t's target); play episodes keep all steps."""
  cam = geometry.camera_to_dict(env.camera)
  B, T = traj["action"].shape[:2]
  fs = first_success(traj["success"])
  eps = []
  for b in range(B):
    if only_success and fs[b] < 0:
      continue
    end = T if (source == "play" or fs[b] < 0) else min(T, fs[b] + 1 + tail)
    ep = {
        "image": np.asarray(traj["image"][b, :end], np.uint8),
        "pose": np.asarray(traj["pose"][b, :end], np.float32),
        "gripper": np.asarray(traj["gripper"][b, :end], np.float32),
        "action": np.asarray(traj["action"][b, :end], np.float32),
        "task": env.task.name, "source": source, "camera": cam,
        "hand_eye": np.asarray(env.hand_eye, np.float32),
        "sim_state": {k: np.asarray(v[b, :end], np.float32) for k, v in traj["sim_state"].items()},
        "meta": dict(meta or {}, success=bool(fs[b] >= 0), success_step=int(fs[b]), index=int(b)),
    }
    q = ep["action"][:, 3:7]
    ep["action"][:, 3:7] = q / np.linalg.norm(q, axis=-1, keepdims=True)
    eps.append(ep)
  return eps
