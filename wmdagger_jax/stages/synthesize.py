"""Stage `synthesize`: corrective action plans over the task demos, rolled out by the world model.

Inputs: collect/demos (expert episodes), tokenizer/ + world_model/ (`load_world_model`).
Outputs (out_dir):
  plan.npz              the N clips: episode, pivot, direction, next_motion, pivot_action, actions [N,2k,8]
  shards/shard_*.npz    per shard of `synthesis.shard_size` clips: rows [S], frames uint8 [S, 2k, H, W, 3]
                        (Î_1..Î_2k) and, for sim demos, true_frames (the simulator replayed from sim_state
                        at m with the same actions). A restarted run skips the shards already on disk.
  synthesis.json        config-derived facts (k, step length, context, continuation) and timings
"""

from __future__ import annotations

import math
import pathlib
import time

import jax
import numpy as np

from wmdagger_jax import parallel, pipeline
from wmdagger_jax.aggregation import corrective, rollout

PLAN_FILE = "plan.npz"


def load_demos(collect_dir) -> list[dict]:
  from wmdagger_jax.stages.tokenizer import load_collect_episodes
  eps = [e for e in load_collect_episodes(collect_dir, include_play=False) if e["source"] == "expert"]
  if not eps:
    raise ValueError(f"no expert episodes in {collect_dir}/demos: nothing to synthesise from")
  return eps


def plan_workspace(config, demos):
  """The box deviations stay in (config `synthesis.workspace`): None, or (lo [3], hi [3]) metres.
  "sim" is the sim task's reachable TCP box (`sim.env.Env.workspace`) for sim demos, None otherwise."""
  from wmdagger_jax import config as wm_config
  ws = wm_config.parse_workspace(config.synthesis.workspace)
  if ws != "sim":
    return ws
  if not rollout.has_sim_state(demos):
    return None
  from wmdagger_jax.sim.env import make_task, workspace_box
  box = workspace_box(make_task(config.sim))  # the env's own box, without building its MJX model
  return (tuple(map(float, box[0])), tuple(map(float, box[1])))


def make_plan(config, demos) -> dict:
  s = config.synthesis
  return corrective.synthesize_plan(
      jax.random.fold_in(jax.random.key(config.seed), 6), demos, s.num_samples, s.deviation_steps,
      min_angle_deg=s.min_angle_deg, context=config.data.context_frames,
      horizon=max(1, s.continuation_steps), rotation_deg=s.rotation_deviation_deg,
      workspace=plan_workspace(config, demos), scale_min=s.deviation_scale_min)


def load_or_make_plan(out_dir, config, demos) -> dict:
  path = pathlib.Path(out_dir) / PLAN_FILE
  if path.exists():
    with np.load(path) as z:
      return {k: z[k] for k in z.files}
  plan = make_plan(config, demos)  # deterministic: every process of a multi-host run makes the same
  if parallel.is_main_process():
    rollout.write_shard(path, **plan)
  return plan


def ground_truth_replay(config, demos):
  """The simulator replay for sim demos (episodes with sim_state), None otherwise or if switched off."""
  if not (config.synthesis.ground_truth and rollout.has_sim_state(demos)):
    return None
  from wmdagger_jax.sim.env import make_env
  from wmdagger_jax.sim.expert import safe_batch
  env = make_env(config.sim, render=True)
  # Capped on CPU like every other MJX batch (XLA:CPU deadlocks on large vmapped MJX scans).
  return rollout.make_replay(env, safe_batch(config.synthesis.batch_size))


def synthesize(config, demos, out_dir, *, world_model, replay=None, progress=None, log=None) -> dict:
  """Plans (or reloads) the clips and rolls out every shard not yet on disk.

  world_model: (WorldModel-like with `.spec.context_frames` and `.rollout(...)`, params, camera, hand_eye),
  as `stages.world_model.load_world_model` returns. replay: None or `replay(sim_states, actions [n,2k,8])
  -> uint8 [n, 2k, H, W, 3]` giving the true frames (`rollout.make_replay`)."""
  s, p = config.synthesis, config.data.context_frames
  out_dir = pathlib.Path(out_dir)
  plan = load_or_make_plan(out_dir, config, demos)
  n = len(plan["pivot"])
  wm, params, camera, hand_eye = world_model
  if wm.spec.context_frames != p:
    raise ValueError(f"the world model uses {wm.spec.context_frames} context frames, data.context_frames={p}")
  roll = rollout.BatchedRollout(wm, params, camera, hand_eye, batch_size=s.batch_size,
                                num_steps=config.world_model.sample_steps, sampler=config.world_model.sampler,
                                guidance=config.world_model.guidance)
  num_shards = math.ceil(n / s.shard_size)
  todo = [i for i in range(num_shards) if not rollout.shard_path(out_dir / "shards", i).exists()]
  rng = jax.random.fold_in(jax.random.key(config.seed), 66)
  it = progress(todo, total=num_shards, initial=num_shards - len(todo), desc="shards") if progress else todo
  t_wm = t_gt = 0.0
  done = 0
  for i in it:
    rows = np.arange(i * s.shard_size, min(n, (i + 1) * s.shard_size))
    ctx = rollout.context_frames(demos, plan, rows, p)
    acts = rollout.rollout_actions(demos, plan, rows, p, wm.spec.condition_source)
    t0 = time.time()
    frames = roll(ctx, acts, jax.random.fold_in(rng, i))
    dt = time.time() - t0
    t_wm += dt
    arrays = {"rows": rows, "frames": frames}
    if replay is not None:
      t0 = time.time()
      arrays["true_frames"] = replay(rollout.sim_states_at(demos, plan, rows), plan["actions"][rows])
      t_gt += time.time() - t0
    if parallel.is_main_process():
      rollout.write_shard(rollout.shard_path(out_dir / "shards", i), **arrays)
    done += len(rows)
    if log:
      log("synthesize", int(rows[-1]) + 1, {"clips_per_s": len(rows) / max(dt, 1e-9)})
  info = {"num_clips": int(n), "num_shards": int(num_shards), "shards_computed_now": len(todo),
          "deviation_steps": int(s.deviation_steps), "context_frames": int(p),
          "continuation_steps": int(s.continuation_steps), "step_length_m": float(plan["step_length"]),
          "min_angle_deg": float(s.min_angle_deg), "ground_truth": replay is not None,
          "shortened_by_workspace": int(np.sum(plan.get("step_scale", np.ones(n))
                                               < plan.get("deviation_scale", np.ones(n)) - 1e-6)),
          "world_model_seconds": round(t_wm, 2), "ground_truth_seconds": round(t_gt, 2),
          "world_model_clips_per_s": round(done / t_wm, 2) if done and t_wm else None}
  if parallel.is_main_process():
    pipeline.write_json_atomic(out_dir / "synthesis.json", info)
  return info


@pipeline.stage("synthesize", sections=("seed", "sim", "data", "tokenizer", "world_model", "synthesis"),
                deps=("collect", "tokenizer", "world_model"))
def run(ctx) -> dict:
  from wmdagger_jax.stages.world_model import load_world_model
  demos = load_demos(ctx.input_dir("collect"))
  wm = load_world_model(ctx.input_dir("world_model"), ctx.input_dir("tokenizer"))
  return synthesize(ctx.config, demos, ctx.out_dir, world_model=wm, replay=ground_truth_replay(ctx.config, demos),
                    progress=ctx.progress, log=ctx.log.write)
