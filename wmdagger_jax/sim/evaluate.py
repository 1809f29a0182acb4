"""Vectorised closed-loop evaluation: the policy inside the jitted rollout, action chunks re-planned.

`evaluate(policy_fn, task_or_config, num_episodes, seed, batch_size=..., execute_steps=...)` runs
`num_episodes` episodes as ceil(N / batch_size) batches; episode i's initial state comes from
`fold_in(PRNGKey(seed), i)` alone, so every method meets the same initial states whatever the batch
size. With several devices the batch is sharded over the `data` mesh axis (batch_size must divide).
Each re-planning step calls `policy_fn(image uint8 [B, H, W, 3], pose f32 [B, 7], gripper=f32 [B],
rng=key) -> absolute action chunk [B, horizon, 8]` (e.g. `training.policy.Policy`) and executes the
first `execute_steps` actions. An env stops moving once it succeeded (its state is frozen).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from wmdagger_jax import parallel
from wmdagger_jax.sim import env as sim_env
from wmdagger_jax.sim import expert as sim_expert
from wmdagger_jax.sim import rollout as sim_rollout
from wmdagger_jax.sim import tasks as sim_tasks


def _make_env(task_or_config, **env_kwargs):
  if isinstance(task_or_config, sim_env.Env):
    return task_or_config
  if isinstance(task_or_config, str):
    return sim_env.Env(sim_tasks.get_task(task_or_config), **env_kwargs)
  return sim_env.make_env(task_or_config, **env_kwargs)


def episode_keys(seed: int, num_episodes: int):
  """Per-episode reset keys [N]: episode i's initial state depends on (seed, i) only."""
  base = jax.random.PRNGKey(seed)
  return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(num_episodes))


def _program(env, apply_fn, *, execute_steps: int, max_steps: int | None, video_envs: int | None):
  """jit(fn(keys [B], rng, variables) -> {"success" bool [B], "length" int [B], "video" uint8 [V, T+1, H, W, 3]?}),
  length = control steps until the first success (max_steps when never).

  apply_fn(variables, image, pose, gripper=, rng=) -> absolute chunk [B, horizon, 8]; `variables` is a
  traced argument, so policies that differ only in weights/statistics share the compiled program.
  video_envs: frames of the first V envs are recorded (None: all, 0: none)."""
  max_steps = int(max_steps or env.max_episode_steps)
  if execute_steps <= 0:
    raise ValueError(f"execute_steps={execute_steps} must be positive")
  n_plans = math.ceil(max_steps / execute_steps)

  def run(keys, rng, variables):
    s = jax.vmap(env.reset)(keys)
    B = keys.shape[0]
    V = B if video_envs is None else min(int(video_envs), B)

    def plan(s, first, i):
      chunk = apply_fn(variables, s.obs["image"], s.obs["pose"], gripper=s.obs["gripper"],
                       rng=jax.random.fold_in(rng, i))
      chunk = jnp.asarray(chunk, jnp.float32)
      if chunk.ndim != 3 or chunk.shape[-1] != 8 or chunk.shape[1] < execute_steps:
        raise ValueError(f"policy_fn must return [B, horizon >= {execute_steps}, 8], got {chunk.shape}")
      return chunk, first

    def act(s, first, chunk, j, t):
      return chunk[:, j], first, {}

    def after(s, new, first, t):  # an env stops moving once it succeeded (or ran out of steps)
      frozen = s.info["success"] | (t >= max_steps)
      s = jax.tree.map(lambda a, b: jnp.where(frozen.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), s, new)
      first = jnp.where((first < 0) & s.info["success"] & ~frozen, t + 1, first)
      return s, first, ({"frames": s.obs["image"][:V]} if V else {})

    img0 = s.obs["image"][:V]
    first0 = jnp.where(s.info["success"], 0, -1).astype(jnp.int32)
    s, first, recs = sim_rollout.closed_loop(jax.vmap(env.step), s, first0, plan=plan, act=act, after=after,
                                             num_plans=n_plans, steps_per_plan=execute_steps)
    out = {"success": first >= 0, "length": jnp.where(first >= 0, first, max_steps)}
    if V:
      frames = recs["frames"]
      v = frames.reshape((n_plans * execute_steps, V) + frames.shape[3:])[:max_steps]
      out["video"] = jnp.concatenate([img0[None], v], 0).swapaxes(0, 1)
    return out

  return jax.jit(run)


_PROGRAMS: dict = {}  # (env, policy signature, execute_steps, max_steps, video_envs) -> jitted program


def _policy_program(env, policy_fn, execute_steps, max_steps, video_envs):
  """(program, variables): one compiled rollout per env and policy structure. A policy with
  `signature`, `variables` and `apply` (training.policy.Policy) reuses the program of an earlier call
  with the same env object and signature (e.g. the next method of the evaluate stage); any other
  callable gets its own program with no variables."""
  if all(hasattr(policy_fn, a) for a in ("signature", "variables", "apply")):
    key = (env, policy_fn.signature, execute_steps, max_steps, video_envs)
    if key not in _PROGRAMS:
      if len(_PROGRAMS) >= 8:
        _PROGRAMS.clear()
      _PROGRAMS[key] = _program(env, policy_fn.apply, execute_steps=execute_steps, max_steps=max_steps,
                                video_envs=video_envs)
    return _PROGRAMS[key], policy_fn.variables
  prog = _program(env, lambda _, *a, **k: policy_fn(*a, **k), execute_steps=execute_steps, max_steps=max_steps,
                  video_envs=video_envs)
  return prog, None


def evaluate(policy_fn, task, num_episodes: int = 32, seed: int = 0, *, batch_size: int = 32,
             execute_steps: int = 8, num_videos: int = 0, max_steps: int | None = None, progress=None,
             **env_kwargs) -> dict:
  """Success of `policy_fn` over `num_episodes` fixed episodes.

  task: an `Env`, a task name (+ env_kwargs) or the `sim` config section (pass the same `Env` to
  several calls to reuse the compiled rollout). Returns {"success" bool [N], "length" int [N],
  "success_rate" float, "videos" uint8 [V, T+1, H, W, 3] (if num_videos)}.
  One jitted program per call (per env and policy signature across calls) runs every batch, the
  video episodes included: it records the frames of the first min(num_videos, batch_size) envs of
  each batch. progress: optional `progress(iterable, total=, desc=)` (tqdm-like) over the batches.
  On the CPU backend batch_size is capped at `expert.CPU_MAX_BATCH` (larger batches deadlocked
  XLA:CPU here); results do not depend on the batching.
  """
  if num_episodes <= 0 or batch_size <= 0:
    raise ValueError(f"num_episodes={num_episodes} and batch_size={batch_size} must be positive")
  env = _make_env(task, **env_kwargs)
  if not env.do_render:
    raise ValueError("evaluate needs an env that renders images (render=True)")
  mesh = parallel.make_mesh()
  if mesh.size == 1:
    batch_size = sim_expert.safe_batch(min(batch_size, num_episodes))  # CPU: <= 8 (XLA:CPU deadlock)
  parallel.check_divisible(batch_size, mesh, "eval batch_size")
  video_envs = min(int(num_videos), batch_size)
  fn, variables = _policy_program(env, policy_fn, int(execute_steps), max_steps, video_envs)
  keys = np.asarray(episode_keys(seed, num_episodes))  # raw uint32 [N, 2] keys
  rng = jax.random.PRNGKey(seed + 1)
  succ, length, videos = [], [], []
  starts = range(0, num_episodes, batch_size)
  it = progress(starts, total=len(starts), desc="batches") if progress is not None else starts
  for start in it:
    n = min(batch_size, num_episodes - start)
    k = keys[start:start + n]
    if n < batch_size:
      k = np.concatenate([k, np.repeat(k[-1:], batch_size - n, 0)])
    kk = jax.device_put(jnp.asarray(k), parallel.data_sharding(mesh)) if mesh.size > 1 else jnp.asarray(k)
    out = fn(kk, jax.random.fold_in(rng, start), variables)
    succ.append(np.asarray(out["success"])[:n])
    length.append(np.asarray(out["length"])[:n])
    if video_envs and start < num_videos:
      videos.append(np.asarray(out["video"])[:min(n, num_videos - start, video_envs)])
  res = {"success": np.concatenate(succ), "length": np.concatenate(length)}
  res["success_rate"] = float(res["success"].mean())
  if videos:
    res["videos"] = np.concatenate(videos)
  return res
