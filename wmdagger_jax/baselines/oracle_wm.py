"""Oracle world model: the synthesised recovery clips of WM-DAgger with the simulator's own frames.

The same corrective plans (synthesize/plan.npz) are replayed in the simulator from the demo's saved
state at each pivot m with the same 2k actions, so the recovery frames are exactly what a perfect
world model would render (the upper bound of WM-DAgger). The synthesize stage already stores these
frames as `true_frames` when `synthesis.ground_truth` is on; otherwise they are rendered here with
`aggregation.rollout.make_replay` (the sim's `Env.replay_from`). No filter: a perfect model needs none.

Two diagnostics use the same clips and labels with other frames (`virtual_episodes(frames=...)`):
"oracle_wm_roundtrip" passes the simulator's frames through the tokenizer's round trip
decode(encode(x)) (a world model perfect in its latent space), "copy_pivot" replaces every frame by the
real pivot frame I_m (no displacement at all in the images).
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


FRAME_SOURCES = ("oracle_wm", "oracle_wm_roundtrip", "copy_pivot")


def virtual_episodes(ctx, demos, frames: str = "oracle_wm") -> list[dict]:
  """Every clip's recovery phase in the D_virtual format, with the frames of `frames` (FRAME_SOURCES,
  the module docstring): the simulator's, their tokenizer round trip, or copies of I_m."""
  from wmdagger_jax.aggregation import rollout
  from wmdagger_jax.stages import policy as policy_stage
  if frames not in FRAME_SOURCES:
    raise ValueError(f"oracle frames {frames!r}; expected one of {FRAME_SOURCES}")
  synth = ctx.input_dir("synthesize")
  if frames == "copy_pivot":
    with np.load(synth / "plan.npz") as z:
      plan = {k: z[k] for k in z.files}
    real = rollout.real_frames(demos, plan)
    clips = np.broadcast_to(real[:, None], (len(real), plan["actions"].shape[1]) + real.shape[1:])
  else:
    clips = true_frames(ctx.config, demos, synth)
    if frames == "oracle_wm_roundtrip":
      from wmdagger_jax.stages.world_model import load_world_model, reconstruct
      wm, params, _, _ = load_world_model(ctx.input_dir("world_model"), ctx.input_dir("tokenizer"))
      flat = clips.reshape((-1,) + clips.shape[2:])
      clips = reconstruct(wm, params, flat, ctx.config.synthesis.batch_size).reshape(clips.shape)
  eps = policy_stage.all_clips(ctx.config, demos, synth, ctx.input_dir("filter"), frames=clips)
  for ep in eps:
    ep["meta"]["oracle"] = {"oracle_wm": "simulator", "oracle_wm_roundtrip": "simulator, tokenizer round trip",
                            "copy_pivot": "copies of I_m"}[frames]
  return eps
