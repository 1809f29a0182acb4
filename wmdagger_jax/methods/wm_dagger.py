"""wm_dagger (ours) and its ablations: the policy trained on D ∪ D_virtual, the world model's
recovery clips that the consistency filter kept (filter/d_virtual).

The ablations of the paper's Table 3 change one part of the method:
  wm_dagger_no_play    the world model trained without the play data (world_model.use_play_data=False)
  wm_dagger_no_filter  every synthesised clip's recovery phase, no filter
  wm_dagger_no_dir     deviations drawn without the direction constraint (synthesis.min_angle_deg=0)
The two with config overrides are built by a nested run of collect..filter with the override
(policy/variants/<name>/, sharing every stage of the run the override leaves unchanged).

Departures from the paper, as rows of their own beside the paper's (diagnostics, not in the default
lists):
  wm_dagger_phase_filter  the filter's threshold computed within each quarter of the demos
                          (filter.groups=phase) at that quarter's 10 % quantile: the measured best
                          filter on 5-shot push (RESULTS.md); a nested run that recomputes only the filter
  wm_dagger_reproject     the filter's clips with each recovery frame the real pivot frame I_m
                          reprojected to its pose through the table's plane where the pivot camera saw
                          the table, and the world model's frame in the holes (aggregation/reproject.py,
                          `data.table_plane_z`, `filter.reproject_views`): geometry where it knows the
                          answer, the world model where it does not; the filter's verdict is the world
                          model's own frames'
  wm_dagger_reproject_no_filter  the same for every clip
"""

from __future__ import annotations

import numpy as np

from wmdagger_jax.methods.base import Inputs, Method


def with_d_virtual(inputs: Inputs) -> tuple[list, dict]:
  """D ∪ D_virtual (of inputs.run: this run's filter, or a variant's)."""
  virtual = inputs.run.d_virtual()
  return list(inputs.demos) + virtual, inputs.facts(virtual)


def with_every_clip(inputs: Inputs) -> tuple[list, dict]:
  """D ∪ the recovery phase of every synthesised clip (the filter's verdict ignored)."""
  virtual = inputs.run.clips(inputs.config, inputs.demos)
  return list(inputs.demos) + virtual, inputs.facts(virtual)


def _reprojected_clips(inputs: Inputs, kept_only: bool) -> tuple[list, dict]:
  from wmdagger_jax.aggregation import reproject  # lazy: the config and the CLI read this registry, no JAX
  generated = inputs.run.shards(inputs.config.synthesis.shard_size)["frames"]
  plan = inputs.run.plan()
  rows = np.flatnonzero(inputs.run.filter_scores()[1]) if kept_only else np.arange(len(plan))
  frames = np.array(generated)  # the clips the filter dropped keep the world model's frames: never read
  if len(rows):
    frames[rows] = reproject.configured_pivots(inputs.config, inputs.demos, plan.take(rows), fill=generated[rows])
  virtual = inputs.run.clips(inputs.config, inputs.demos, frames, kept_only=kept_only)
  for ep in virtual:
    ep["meta"]["frames"] = "I_m reprojected through the table, the world model's frames in the holes"
  return list(inputs.demos) + virtual, inputs.facts(virtual)


def with_reprojected_kept(inputs: Inputs) -> tuple[list, dict]:
  """D ∪ the filter's clips, each recovery frame I_m reprojected with the world model's frame in its holes."""
  return _reprojected_clips(inputs, kept_only=True)


def with_reprojected_every_clip(inputs: Inputs) -> tuple[list, dict]:
  """`with_reprojected_kept` of every clip (the filter's verdict ignored)."""
  return _reprojected_clips(inputs, kept_only=False)


PHASE_FILTER = {"filter.groups": "phase", "filter.threshold": "quantile", "filter.quantile": 0.1}

METHODS = (
    Method("wm_dagger", label="WM-DAgger (ours)", table="main", build=with_d_virtual,
           help="D + the world model's recovery clips kept by the consistency filter (ours)"),
    Method("wm_dagger_no_play", label="w/o Play Data", table="ablation", ablates="wm_dagger", build=with_d_virtual,
           overrides={"world_model.use_play_data": False},
           help="ablation: a world model trained without the play data"),
    Method("wm_dagger_no_filter", label="w/o Filter", table="ablation", ablates="wm_dagger", build=with_every_clip,
           help="ablation: D + every synthesised recovery clip, no filter"),
    Method("wm_dagger_no_dir", label="w/o Dir.", table="ablation", ablates="wm_dagger", build=with_d_virtual,
           overrides={"synthesis.min_angle_deg": 0.0},
           help="ablation: deviations drawn without the direction constraint (min angle 0)"),
    Method("wm_dagger_phase_filter", label="WM-DAgger, per-phase 10 % filter (departure)", table="diagnostic",
           build=with_d_virtual, overrides=PHASE_FILTER,
           help="departure: the filter's threshold per quarter of the demo (filter.groups=phase) at its 10 % quantile"),
    Method("wm_dagger_reproject", label="WM-DAgger, I_m reprojected + WM in the holes (departure)",
           table="diagnostic", build=with_reprojected_kept,
           help="departure: the filter's clips, each recovery frame I_m reprojected through the table where the "
                "pivot camera saw it and the world model's frame in the holes"),
    Method("wm_dagger_reproject_no_filter", label="w/o Filter, I_m reprojected + WM in the holes (departure)",
           table="diagnostic", build=with_reprojected_every_clip,
           help="departure: wm_dagger_reproject for every synthesised clip, no filter"),
)
