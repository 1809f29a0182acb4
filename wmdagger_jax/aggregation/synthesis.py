"""Synthesis: the corrective Plan over the expert demos, rolled out by the world model, in shards.

    info = synthesize(config, demos, out_dir, world_model=load_world_model(...), replay=ground_truth_replay(...))

Writes into out_dir:
  plan.npz              the N clips (corrective.Plan)
  shards/shard_*.npz    per shard of `synthesis.shard_size` clips: rows [S], frames uint8 [S, 2k, H, W, 3]
                        (Î_1..Î_2k) and, for sim demos, true_frames (the simulator replayed from
                        sim_state at m with the same actions). A restarted call skips the shards on disk.
  synthesis.json        config-derived facts (k, step length, context, continuation) and timings

With `synthesis.draws` = D > 1 (a departure) each shard is rolled out D times with independent noise
and recovery frame Î_{k+j} (j = 0 .. k-1) comes from draw j mod D (`frame_draws`); the deviation frames,
which D_virtual does not keep, are the first draw's. A clip's recovery frames then do not all come from
one sample (the DMD-style generator makes each of its frames alone). D = 1 is the paper's one sample a
clip, the same frames as before the key existed. World-model time grows D-fold (2.1x for D = 4 at the
tiny sizes on the CPU, where compilation is a large share: RESULTS.md).
"""

from __future__ import annotations

import math
import pathlib
import time

import jax
import numpy as np

from wmdagger_jax import config as wm_config
from wmdagger_jax import parallel, workdir
from wmdagger_jax.aggregation import corrective, rollout
from wmdagger_jax.sim import env as sim_env
from wmdagger_jax.sim import expert as sim_expert

PLAN_FILE = "plan.npz"
SHARDS_DIR = "shards"
INFO_FILE = "synthesis.json"


def plan_workspace(config, demos):
  """The box deviations stay in (config `synthesis.workspace`): None, or (lo [3], hi [3]) metres.
  "sim" is the sim task's reachable TCP box (`sim.env.Env.workspace`) for sim demos, None otherwise."""
  ws = wm_config.parse_workspace(config.synthesis.workspace)
  if ws != "sim":
    return ws
  if not rollout.has_sim_state(demos):
    return None
  box = sim_env.workspace_box(sim_env.make_task(config.sim))  # the env's own box, without building its MJX model
  return (tuple(map(float, box[0])), tuple(map(float, box[1])))


def make_plan(config, demos) -> corrective.Plan:
  """The Plan of `synthesis.num_samples` clips over `demos` (a pure function of the config and the
  demos: every process of a multi-host run makes the same)."""
  s = config.synthesis
  return corrective.synthesize_plan(
      jax.random.fold_in(jax.random.key(config.seed), 6), demos, s.num_samples, s.deviation_steps,
      min_angle_deg=s.min_angle_deg, context=config.data.context_frames,
      horizon=max(1, s.continuation_steps), rotation_deg=s.rotation_deviation_deg,
      workspace=plan_workspace(config, demos), scale_min=s.deviation_scale_min)


def load_or_make_plan(out_dir, config, demos) -> corrective.Plan:
  """out_dir/plan.npz if a previous (interrupted) call wrote it, else a new plan (saved there)."""
  path = pathlib.Path(out_dir) / PLAN_FILE
  if path.exists():
    return corrective.Plan.load(path)
  plan = make_plan(config, demos)
  if parallel.is_main_process():
    plan.save(path)
  return plan


def ground_truth_replay(config, demos):
  """The simulator replay for sim demos (episodes with sim_state), None otherwise or if switched off."""
  if not (config.synthesis.ground_truth and rollout.has_sim_state(demos)):
    return None
  env = sim_env.make_env(config.sim, render=True)
  # Capped on CPU like every other MJX batch (XLA:CPU deadlocks on large vmapped MJX scans).
  return rollout.make_replay(env, sim_expert.safe_batch(config.synthesis.batch_size))


def frame_draws(deviation_steps: int, draws: int) -> np.ndarray:
  """int [2k]: the draw each of Î_1 .. Î_2k is taken from: 0 for the k deviation frames, j mod draws for
  the recovery frame Î_{k+j}. ValueError unless 1 <= draws <= k."""
  k, d = int(deviation_steps), int(draws)
  if not 1 <= d <= k:
    raise ValueError(f"synthesis.draws={d} must be in [1, synthesis.deviation_steps={k}]")
  return np.concatenate([np.zeros(k, np.int64), np.arange(k) % d])


def roll_draws(roll, context, actions, key, source: np.ndarray) -> np.ndarray:
  """uint8 [n, 2k, H, W, 3]: `roll(context, actions, key)` (the first draw, the only one when `source`,
  a `frame_draws` array, names draw 0 alone), its frames replaced where `source` names draw d >= 1 by
  those of `roll(..., fold_in(key, d))`."""
  frames = roll(context, actions, key)
  draws = int(source.max()) + 1
  if draws > 1:
    frames = np.array(frames)  # writable
    for d in range(1, draws):
      cols = np.flatnonzero(source == d)
      frames[:, cols] = roll(context, actions, jax.random.fold_in(key, d))[:, cols]
  return frames


def synthesize(config, demos, out_dir, *, world_model, replay=None, progress=None, log=None) -> dict:
  """Plans (or reloads) the clips and rolls out every shard not yet on disk; returns synthesis.json.

  world_model: (WorldModel-like with `.spec.context_frames` and `.rollout(...)`, params, camera, hand_eye),
  as `training.world_model.load_world_model` returns. replay: None or `replay(sim_states, actions [n,2k,8])
  -> uint8 [n, 2k, H, W, 3]` giving the true frames (`rollout.make_replay`). log(step, values):
  clips per second, step = clips done."""
  s, p = config.synthesis, config.data.context_frames
  draws = int(s.get("draws", 1))
  source = frame_draws(s.deviation_steps, draws)  # refuses a bad value before any rollout
  out_dir = pathlib.Path(out_dir)
  plan = load_or_make_plan(out_dir, config, demos)
  n = len(plan)
  wm, params, camera, hand_eye = world_model
  if wm.spec.context_frames != p:
    raise ValueError(f"the world model uses {wm.spec.context_frames} context frames, data.context_frames={p}")
  roll = rollout.BatchedRollout(wm, params, camera, hand_eye, batch_size=s.batch_size,
                                num_steps=config.world_model.sample_steps, sampler=config.world_model.sampler,
                                guidance=wm_config.synthesis_guidance(config))
  num_shards = math.ceil(n / s.shard_size)
  todo = [i for i in range(num_shards) if not rollout.shard_path(out_dir / SHARDS_DIR, i).exists()]
  rng = jax.random.fold_in(jax.random.key(config.seed), 66)
  it = progress(todo, total=num_shards, initial=num_shards - len(todo), desc="shards") if progress else todo
  t_wm = t_gt = 0.0
  done = 0
  for i in it:
    rows = np.arange(i * s.shard_size, min(n, (i + 1) * s.shard_size))
    ep, pv = plan.episode[rows], plan.pivot[rows]
    ctx = rollout.context_frames(demos, ep, pv, p)
    acts = rollout.rollout_actions(demos, ep, pv, plan.actions[rows], p, wm.spec.condition_source)
    t0 = time.time()
    frames = roll_draws(roll, ctx, acts, jax.random.fold_in(rng, i), source)
    dt = time.time() - t0
    t_wm += dt
    arrays = {"rows": rows, "frames": frames}
    if replay is not None:
      t0 = time.time()
      arrays["true_frames"] = replay(rollout.sim_states_at(demos, ep, pv), plan.actions[rows])
      t_gt += time.time() - t0
    if parallel.is_main_process():
      rollout.write_shard(rollout.shard_path(out_dir / SHARDS_DIR, i), **arrays)
    done += len(rows)
    if log:
      log(int(rows[-1]) + 1, {"clips_per_s": len(rows) / max(dt, 1e-9)})
  info = {"num_clips": int(n), "num_shards": int(num_shards), "shards_computed_now": len(todo),
          "deviation_steps": int(s.deviation_steps), "context_frames": int(p),
          "continuation_steps": int(s.continuation_steps), "step_length_m": float(plan.step_length),
          "min_angle_deg": float(s.min_angle_deg), "guidance": roll.guidance, "draws": draws,
          "ground_truth": replay is not None,
          "shortened_by_workspace": int(np.sum(plan.step_scale < plan.deviation_scale - 1e-6)),
          "world_model_seconds": round(t_wm, 2), "ground_truth_seconds": round(t_gt, 2),
          "world_model_clips_per_s": round(done / t_wm, 2) if done and t_wm else None}
  if parallel.is_main_process():
    workdir.write_json(out_dir / INFO_FILE, info)
  return info


def read_shards(synth_dir, num_clips: int, shard_size: int) -> dict[str, np.ndarray]:
  """Every shard of a synthesis of `num_clips` clips in synth_dir, concatenated ({"rows" [N],
  "frames" [N, 2k, H, W, 3], "true_frames" (same) if replayed}); ValueError when they do not cover
  the plan's clips in order."""
  n = int(num_clips)
  shards = rollout.read_shards(pathlib.Path(synth_dir) / SHARDS_DIR, -(-n // shard_size))
  if not np.array_equal(shards["rows"], np.arange(n)):
    raise ValueError(f"the shards in {synth_dir} do not cover the plan's {n} clips in order")
  return shards
