"""Stage `collect`: few-shot expert demos D and goal-agnostic play data D_P from the MJX simulator.

Outputs (out_dir):
  demos/        RLDS (`data.rlds.write_episodes`): `data.num_demos` successful scripted-expert
                episodes (source "expert", with sim_state for exact replay), seeds from `seed`
  play/         RLDS: ceil(data.play_steps / data.play_episode_steps) play episodes of
                data.play_episode_steps steps each (source "play"), omitted when play_steps = 0
  videos/demo_<i>.mp4|gif   the first few demos
  collect.json  counts, the expert's success rate over every attempted episode, timings

Expert episodes are rolled out `sim.num_envs` at a time (at most `expert.CPU_MAX_BATCH` on CPU,
where larger batches deadlocked XLA:CPU) until enough succeeded (at most
`MAX_ATTEMPT_FACTOR * num_demos` attempts); only successful ones are kept. An episode whose
simulation diverged (a non-finite pose, action or sim_state: MJX blew up, e.g. measured on
pick_place:tiny's play data, a bar squeezed by half-closed fingers spun up to 1e11 rad/s within 6
steps) is dropped and counted (`demos_diverged`, `play_diverged`); play episodes are topped up with
fresh keys; more than `MAX_DIVERGED` and `MAX_DIVERGED_FRACTION` of them diverged stops the stage.
"""

from __future__ import annotations

import math
import pathlib
import shutil
import time

import jax
import numpy as np

from wmdagger_jax import pipeline
from wmdagger_jax.data import episodes as wm_episodes

MAX_ATTEMPT_FACTOR = 10
MAX_DIVERGED_FRACTION, MAX_DIVERGED = 0.1, 2  # play episodes may diverge: up to the larger of the two
NUM_VIDEOS = 3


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
  from wmdagger_jax.sim import expert
  want, B = config.data.num_demos, expert.safe_batch(min(config.sim.num_envs, 256))
  fn = expert.rollout_fn(env, lambda _: expert.expert_controller(env, expert_noise(config)),
                         env.max_episode_steps)
  kept, attempted, succeeded, diverged, b = [], 0, 0, 0, 0
  bar = progress(total=want, desc="expert demos") if progress is not None else None
  while len(kept) < want:
    if attempted >= MAX_ATTEMPT_FACTOR * want:
      raise RuntimeError(f"the {env.task.name} expert succeeded in only {succeeded}/{attempted} episodes; "
                         f"cannot collect data.num_demos={want} (sim.max_episode_steps="
                         f"{env.max_episode_steps} too short, or sim.demo_noise too large?)")
    traj = expert.run_batches(fn, jax.random.fold_in(rng, b), B, B)
    eps = expert.to_episodes(env, traj, source="expert", meta={"batch": b})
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
  from wmdagger_jax.sim import expert, play
  d = config.data
  n = math.ceil(d.play_steps / d.play_episode_steps)
  if n == 0:
    return [], 0
  fn = expert.rollout_fn(env, lambda _: play.play_controller(env, p_hold_orientation=d.play_hold_orientation),
                         d.play_episode_steps)
  B = expert.safe_batch(min(n, config.sim.num_envs, 256))
  bar = progress(total=math.ceil(n / B), desc="play batches") if progress is not None else None
  kept, diverged, extra = [], 0, 0
  try:
    todo, key = n, rng
    while todo > 0:
      traj = expert.run_batches(_with_bar(fn, bar), key, todo, B)
      eps = expert.to_episodes(env, traj, source="play", only_success=False)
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


def _write(path: pathlib.Path, episodes):
  from wmdagger_jax.data import rlds  # lazy: tfds
  if path.exists():  # a partial write of an interrupted run: redo it
    shutil.rmtree(path)
  rlds.write_episodes(str(path), episodes)


# the data keys collect reads (the others, e.g. the world model's window sizes, do not change its outputs)
COLLECT_KEYS = ("data.num_demos", "data.play_steps", "data.play_episode_steps", "data.play_hold_orientation")


@pipeline.stage("collect", sections=("seed", "sim") + COLLECT_KEYS)
def run(ctx) -> dict:
  from wmdagger_jax.sim import env as sim_env
  c = ctx.config
  out = pathlib.Path(ctx.out_dir)
  t0 = time.time()
  env = sim_env.make_env(c.sim, render=True)
  rng = jax.random.fold_in(jax.random.PRNGKey(c.seed), 7)
  demos, stats = collect_demos(env, c, jax.random.fold_in(rng, 0),
                               log=lambda step, m: ctx.log.write("collect", step, m), progress=ctx.progress)
  t_demo = time.time() - t0
  play, play_diverged = collect_play(env, c, jax.random.fold_in(rng, 1), progress=ctx.progress)
  t_play = time.time() - t0 - t_demo
  if ctx.is_main:
    _write(out / "demos", demos)
    if play:
      _write(out / "play", play)
    from wmdagger_jax import report
    for i, ep in enumerate(demos[:NUM_VIDEOS]):
      report.write_video(ep["image"], out / "videos" / f"demo_{i}", scale=2)
  summary = {"task": c.sim.task, "num_demos": len(demos), "num_play_episodes": len(play),
             "demo_steps": int(sum(len(e["action"]) for e in demos)),
             "play_steps": int(sum(len(e["action"]) for e in play)),
             "expert_attempted": stats["attempted"], "expert_succeeded": stats["succeeded"],
             "expert_success_rate": stats["succeeded"] / max(1, stats["attempted"]),
             "demos_diverged": stats["diverged"], "play_diverged": play_diverged,
             "seconds_demos": t_demo, "seconds_play": t_play}
  ctx.write_json("collect.json", summary)
  return summary
