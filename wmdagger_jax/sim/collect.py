"""The few-shot task demos D and the goal-agnostic play data D_P of a config, from the MJX simulator.

Expert episodes are rolled out `sim.num_envs` at a time (at most `expert.CPU_MAX_BATCH` on CPU,
where larger batches deadlocked XLA:CPU) until enough succeeded (at most
`MAX_ATTEMPT_FACTOR * num_demos` attempts); only successful ones are kept. An episode whose
simulation diverged (a non-finite pose, action or sim_state: MJX blew up, e.g. a bar squeezed by
half-closed fingers spinning up within a few steps, seen in pick_place's play data) is dropped and
counted; play episodes are topped up with fresh keys; more than `MAX_DIVERGED` and
`MAX_DIVERGED_FRACTION` of them diverged is an error (the scene's physics is unstable under play).
"""

from __future__ import annotations

import math

import jax

from wmdagger_jax.data import episodes as wm_episodes
from wmdagger_jax.sim import expert as sim_expert
from wmdagger_jax.sim import play as sim_play

MAX_ATTEMPT_FACTOR = 10
MAX_DIVERGED_FRACTION, MAX_DIVERGED = 0.1, 2  # play episodes may diverge: up to the larger of the two


def expert_noise(config) -> dict:
  return {"waypoint": float(config.sim.demo_noise), "timing": float(config.sim.timing_noise)}


def _with_bar(fn, bar):
  """`fn` (a rollout_fn) that advances `bar` by one batch once the batch's results are on the host."""
  if bar is None:
    return fn

  def call(keys, arg):
    out = jax.block_until_ready(fn(keys, arg))
    bar.update(1)
    return out
  return call


def collect_demos(env, config, rng, *, log=None, progress=None) -> tuple[list[dict], dict]:
  """Successful expert episodes (exactly data.num_demos) and stats {attempted, succeeded}.
  progress: optional tqdm-like `progress(total=, desc=)`; its bar counts kept demos (the first batch
  includes the rollout's compilation, tens of seconds on CPU)."""
  want, B = config.data.num_demos, sim_expert.safe_batch(min(config.sim.num_envs, 256))
  fn = sim_expert.rollout_fn(env, lambda _: sim_expert.expert_controller(env, expert_noise(config)),
                         env.max_episode_steps)
  kept, attempted, succeeded, diverged, b = [], 0, 0, 0, 0
  bar = progress(total=want, desc="expert demos") if progress is not None else None
  while len(kept) < want:
    if attempted >= MAX_ATTEMPT_FACTOR * want:
      raise RuntimeError(f"the {env.task.name} expert succeeded in only {succeeded}/{attempted} episodes; "
                         f"cannot collect data.num_demos={want} (sim.max_episode_steps="
                         f"{env.max_episode_steps} too short, or sim.demo_noise too large?)")
    traj = sim_expert.run_batches(fn, jax.random.fold_in(rng, b), B, B)
    eps = sim_expert.to_episodes(env, traj, source="expert", meta={"batch": b})
    ok = [e for e in eps if wm_episodes.is_finite(e)]
    diverged += len(eps) - len(ok)
    eps = ok
    attempted += B
    succeeded += len(eps)
    if bar is not None:
      bar.update(min(len(eps), want - len(kept)))
    kept += eps
    if log:
      log(b, {"expert_success_rate": succeeded / attempted})
    b += 1
  if bar is not None:
    bar.close()
  return kept[:want], {"attempted": attempted, "succeeded": succeeded, "diverged": diverged}


def collect_play(env, config, rng, *, progress=None) -> tuple[list[dict], int]:
  """(play episodes, how many diverged and were replaced by episodes from fresh keys)."""
  d = config.data
  n = math.ceil(d.play_steps / d.play_episode_steps)
  if n == 0:
    return [], 0
  fn = sim_expert.rollout_fn(env, lambda _: sim_play.play_controller(env, p_hold_orientation=d.play_hold_orientation),
                         d.play_episode_steps)
  B = sim_expert.safe_batch(min(n, config.sim.num_envs, 256))
  bar = progress(total=math.ceil(n / B), desc="play batches") if progress is not None else None
  kept, diverged, extra = [], 0, 0
  try:
    todo, key = n, rng
    while todo > 0:
      traj = sim_expert.run_batches(_with_bar(fn, bar), key, todo, B)
      eps = sim_expert.to_episodes(env, traj, source="play", only_success=False)
      ok = [e for e in eps if wm_episodes.is_finite(e)]
      diverged += len(eps) - len(ok)
      kept += ok
      if diverged > max(MAX_DIVERGED_FRACTION * n, MAX_DIVERGED):
        raise RuntimeError(f"{diverged} of the {env.task.name} play episodes so far diverged (non-finite "
                           f"simulation state), more than {MAX_DIVERGED} and {MAX_DIVERGED_FRACTION:.0%} of "
                           f"{n}: the scene's physics is unstable under play (sim.substeps, the scene's "
                           f"solver options?)")
      todo, extra = n - len(kept), extra + 1
      key = jax.random.fold_in(rng, 1_000_000 + extra)  # top-up keys never collide with fold_in(rng, b)
      if todo > 0 and bar is not None:
        bar.total += math.ceil(todo / B)
  finally:
    if bar is not None:
      bar.close()
  return kept, diverged
