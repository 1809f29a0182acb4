"""Oracle world model: the synthesised recovery clips of WM-DAgger with the simulator's own frames.

The same corrective plans (synthesize/plan.npz) are replayed in the simulator from the demo's saved
state at each pivot m with the same 2k actions, so the recovery frames are exactly what a perfect
world model would render (the upper bound of WM-DAgger). The synthesize stage already stores these
frames as `true_frames` when `synthesis.ground_truth` is on; otherwise they are rendered here with
`aggregation.rollout.make_replay` (the sim's `Env.replay_from`). No filter: a perfect model needs none.
"""

from __future__ import annotations

import numpy as np


def true_frames(config, demos, synth_dir) -> np.ndarray:
  """uint8 [N, 2k, H, W, 3]: the simulator's frames after each synthesised action."""
  from wmdagger_jax.aggregation import rollout
  with np.load(f"{synth_dir}/plan.npz") as z:
    plan = {k: z[k] for k in z.files}
  n = len(plan["pivot"])
  shards = rollout.read_shards(f"{synth_dir}/shards", -(-n // config.synthesis.shard_size))
  if "true_frames" in shards:
    return shards["true_frames"]
  if not rollout.has_sim_state(demos):
    raise ValueError("oracle_wm needs demos with sim_state (simulated demos) to replay the simulator")
  from wmdagger_jax.sim.env import make_env
  env = make_env(config.sim, render=True)
  replay = rollout.make_replay(env, min(config.synthesis.batch_size, n))
  return replay(rollout.sim_states_at(demos, plan, np.arange(n)), plan["actions"])


def virtual_episodes(ctx, demos) -> list[dict]:
  """Every clip's recovery phase with the simulator's frames, in the D_virtual format."""
  from wmdagger_jax.stages import policy as policy_stage
  synth = ctx.input_dir("synthesize")
  frames = true_frames(ctx.config, demos, synth)
  eps = policy_stage.all_clips(ctx.config, demos, synth, ctx.input_dir("filter"), frames=frames)
  for ep in eps:
    ep["meta"]["oracle"] = "simulator"
  return eps
