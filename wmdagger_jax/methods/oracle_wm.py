"""oracle_wm: WM-DAgger's synthesised recovery clips with the simulator's own frames, a perfect world
model (the upper bound of WM-DAgger), and three diagnostics of the frames with the same clips and labels.

The same corrective plans (synthesize/plan.npz) replayed in the simulator from the demo's saved state
at each pivot m with the same 2k actions: the synthesize stage stores these frames as `true_frames`
when `synthesis.ground_truth` is on, otherwise they are rendered (RunDir.true_frames). No filter: a
perfect model needs none. The diagnostics (not rows of the paper's tables):
  oracle_wm_roundtrip  the simulator's frames through the tokenizer's round trip decode(encode(x)):
                       the blur of the latent space alone, with the true dynamics;
  copy_pivot           every recovery frame replaced by the real pivot frame I_m: what the labels are
                       worth without any displacement in the frames (a world model must beat this);
  reproject_pivot      every recovery frame the reprojection of I_m to its pose through the table's
                       plane (aggregation/reproject.py, `data.table_plane_z`): what geometry alone gives,
                       with no learning (the world model should beat this too);
  oracle_wm_kept       the simulator's frames of only the clips WM-DAgger's filter kept: what the
                       filter's selection (how many clips, which ones) costs with perfect frames, apart
                       from the world model's frames.
"""

from __future__ import annotations

import numpy as np

from wmdagger_jax.methods.base import Inputs, Method


def _with_frames(inputs: Inputs, frames: np.ndarray, oracle: str, kept_only: bool = False) -> tuple[list, dict]:
  """D ∪ every clip's recovery phase (kept_only: of the clips the filter kept) with `frames`
  [N, 2k, H, W, 3]; meta.oracle says whose frames."""
  virtual = inputs.run.clips(inputs.config, inputs.demos, frames, kept_only=kept_only)
  for ep in virtual:
    ep["meta"]["oracle"] = oracle
  return list(inputs.demos) + virtual, inputs.facts(virtual)


def simulator(inputs: Inputs) -> tuple[list, dict]:
  return _with_frames(inputs, inputs.run.true_frames(inputs.config, inputs.demos), "simulator")


def simulator_kept(inputs: Inputs) -> tuple[list, dict]:
  return _with_frames(inputs, inputs.run.true_frames(inputs.config, inputs.demos), "simulator, filter's clips",
                      kept_only=True)


def simulator_roundtrip(inputs: Inputs) -> tuple[list, dict]:
  clips = inputs.run.true_frames(inputs.config, inputs.demos)
  wm, params, _, _ = inputs.run.world_model()
  flat = wm.reconstruct(params, clips.reshape((-1,) + clips.shape[2:]), inputs.config.synthesis.batch_size)
  return _with_frames(inputs, flat.reshape(clips.shape), "simulator, tokenizer round trip")


def pivot_copies(inputs: Inputs) -> tuple[list, dict]:
  from wmdagger_jax.aggregation import rollout  # lazy: the config and the CLI read this registry, no JAX
  plan = inputs.run.plan()
  real = rollout.real_frames(inputs.demos, plan.episode, plan.pivot)
  return _with_frames(inputs, np.broadcast_to(real[:, None], (len(real), plan.actions.shape[1]) + real.shape[1:]),
                      "copies of I_m")


def pivot_reprojections(inputs: Inputs) -> tuple[list, dict]:
  from wmdagger_jax.aggregation import reproject  # lazy: the config and the CLI read this registry, no JAX
  frames = reproject.configured_pivots(inputs.config, inputs.demos, inputs.run.plan())
  return _with_frames(inputs, frames, "I_m reprojected through the table's plane")


METHODS = (
    Method("oracle_wm", label="Oracle WM (simulator renders)", table="main", build=simulator,
           help="the same recovery clips rendered by the simulator (a perfect world model)"),
    Method("oracle_wm_roundtrip", label="Oracle WM through the tokenizer (diagnostic)", table="diagnostic",
           build=simulator_roundtrip, help="diagnostic: oracle_wm's frames through the tokenizer's round trip"),
    Method("copy_pivot", label="Recovery frames = I_m (diagnostic)", table="diagnostic", build=pivot_copies,
           help="diagnostic: every recovery frame replaced by the real pivot frame I_m"),
    Method("reproject_pivot", label="Recovery frames = I_m reprojected (diagnostic)", table="diagnostic",
           build=pivot_reprojections,
           help="diagnostic: every recovery frame the pivot frame I_m reprojected to its pose through the table"),
    Method("oracle_wm_kept", label="Oracle WM, the filter's clips only (diagnostic)", table="diagnostic",
           build=simulator_kept, help="diagnostic: oracle_wm's frames of only the clips WM-DAgger's filter kept"),
)
