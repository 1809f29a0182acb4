"""Vectorised closed-loop evaluation: the policy inside the jitted rollout, action chunks re-planned.

`evaluate(policy_fn, task_or_config, num_episodes, seed, batch_size=..., execute_steps=...)` runs
`num_episodes` episodes as ceil(N / batch_size) batches; episode i's initial state comes from
`fold_in(PRNGKey(seed), i)` alone, so every method meets the same initial states whatever the batch
size. With several devices the batch is sharded over the `data` mesh axis (batch_size must divide).
Each re-planning step calls `policy_fn(image uint8 [B, H, W, 3], pose f32 [B, 7], gripper=f32 [B],
rng=key) -> absolute action chunk [B, horizon, 8]` (e.g. `policy_training.Policy`) and executes the
first `execute_steps` actions. An env stops moving once it succeeded (its state is frozen).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from wmdagger_jax import parallel


def _make_env(task_or_config, **env_kwargs):
  from wmdagger_jax.sim import env as sim_env
  if isinstance(task_or_config, sim_env.Env):
    return task_or_config
  if isinstance(task_or_config, str):
    from wmdagger_jax.sim import tasks
    return sim_env.Env(tasks.get_task(task_or_config), **env_kwargs)
  return sim_env.make_env(task_or_config, **env_kwargs)


def episode_keys(seed: int, num_episodes: int):
  """Per-episode reset keys [N]: episode i's initial state depends on (seed, i) only."""
  base = jax.random.PRNGKey(seed)
  return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(num_episodes))


def make_rollout(env, policy_fn, *, execute_steps: int, max_steps: int | None = None, record_video=False):
  """jit(fn(keys [B], rng) -> {"success" bool [B], "length" int [B], "video" uint8 [B, T, H, W, 3]?}).

  length = control steps until the first success (max_steps when never)."""
  max_steps = int(max_steps or env.max_episode_steps)
  if execute_steps <= 0:
    raise ValueError(f"execute_steps={execute_steps} must be positive")
  n_plans = math.ceil(max_steps / execute_steps)

  def run(keys, rng):
    s = jax.vmap(env.reset)(keys)

    def plan(carry, i):
      s, first = carry
      chunk = policy_fn(s.obs["image"], s.obs["pose"], gripper=s.obs["gripper"], rng=jax.random.fold_in(rng, i))
      chunk = jnp.asarray(chunk, jnp.float32)
      if chunk.ndim != 3 or chunk.shape[-1] != 8 or chunk.shape[1] < execute_steps:
        raise ValueError(f"policy_fn must return [B, horizon >= {execute_steps}, 8], got {chunk.shape}")

      def act(carry, j):
        s, first = carry
        t = i * execute_steps + j
        new = jax.vmap(env.step)(s, chunk[:, j])
        frozen = s.info["success"] | (t >= max_steps)
        s = jax.tree.map(lambda a, b: jnp.where(frozen.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), s, new)
        first = jnp.where((first < 0) & s.info["success"] & ~frozen, t + 1, first)
        return (s, first), (s.obs["image"] if record_video else None)

      (s, first), frames = jax.lax.scan(act, (s, first), jnp.arange(execute_steps))
      return (s, first), frames

    B = keys.shape[0]
    img0 = s.obs["image"]
    first0 = jnp.where(s.info["success"], 0, -1).astype(jnp.int32)
    (s, first), frames = jax.lax.scan(plan, (s, first0), jnp.arange(n_plans))
    out = {"success": first >= 0, "length": jnp.where(first >= 0, first, max_steps)}
    if record_video:
      v = frames.reshape((n_plans * execute_steps, B) + frames.shape[3:])[:max_steps]
      out["video"] = jnp.concatenate([img0[None], v], 0).swapaxes(0, 1)
    return out

  return jax.jit(run)


def evaluate(policy_fn, task, num_episodes: int = 32, seed: int = 0, *, batch_size: int = 32,
             execute_steps: int = 8, num_videos: int = 0, max_steps: int | None = None, **env_kwargs) -> dict:
  """Success of `policy_fn` over `num_episodes` fixed episodes.

  task: an `Env`, a task name (+ env_kwargs) or the `sim` config section. Returns {"success" bool
  [N], "length" int [N], "success_rate" float, "videos" uint8 [V, T+1, H, W, 3] (if num_videos)}.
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
    from wmdagger_jax.sim import expert
    batch_size = expert.safe_batch(min(batch_size, num_episodes))  # CPU: <= 8 (XLA:CPU deadlock)
  parallel.check_divisible(batch_size, mesh, "eval batch_size")
  fn = make_rollout(env, policy_fn, execute_steps=execute_steps, max_steps=max_steps, record_video=False)
  vfn = make_rollout(env, policy_fn, execute_steps=execute_steps, max_steps=max_steps,
                     record_video=True) if num_videos else None
  keys = np.asarray(episode_keys(seed, num_episodes))  # raw uint32 [N, 2] keys
  rng = jax.random.PRNGKey(seed + 1)
  succ, length, videos = [], [], []
  for start in range(0, num_episodes, batch_size):
    n = min(batch_size, num_episodes - start)
    k = keys[start:start + n]
    if n < batch_size:
      k = np.concatenate([k, np.repeat(k[-1:], batch_size - n, 0)])
    use_video = vfn is not None and start < num_videos
    kk = jax.device_put(jnp.asarray(k), parallel.data_sharding(mesh)) if mesh.size > 1 else jnp.asarray(k)
    out = (vfn if use_video else fn)(kk, jax.random.fold_in(rng, start))
    succ.append(np.asarray(out["success"])[:n])
    length.append(np.asarray(out["length"])[:n])
    if use_video:
      videos.append(np.asarray(out["video"])[:min(n, num_videos - start)])
  res = {"success": np.concatenate(succ), "length": np.concatenate(length)}
  res["success_rate"] = float(res["success"].mean())
  if videos:
    res["videos"] = np.concatenate(videos)
  return res
