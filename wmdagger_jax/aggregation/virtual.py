"""D_virtual: the recovery phases of synthesised clips as episodes, and the consistency filter that
picks them (the paper's "Consistency-Guided Filtering Module" applied to a synthesis).

A clip's D_virtual episode (`virtual_episode`) keeps its recovery phase only: frames Î_{k+1} .. Î_2k
labelled a'_{k+2} .. a'_2k, a_m, followed by the expert's next `continuation` frames I_{m+1} .. with
their actions, so a policy chunk of horizon H <= continuation + 1 starting inside the recovery holds
real labels only. `meta.num_recovery_frames` = k says where the recovery ends. With
`synthesis.recovery_frames='mirror'` (a departure, `recovery_images`) the frames at the recovery poses
are the deviation frames at the same poses in reverse and the real I_m at a'_2k.

    summary = run_filter(config, demos, synth_dir, out_dir, wm_bundle)

reads synth_dir (aggregation/synthesis.py: plan.npz, shards/) and writes into out_dir:
  d_virtual/      RLDS dataset of the kept clips' recovery phases, source="virtual", meta: similarity,
                  pivot, direction, encoder, ... (omitted when no clip is kept)
  filter.npz      similarity [N], keep [N] (for the encoder that filtered); with sim demos also each
                  clip's PSNR against the simulator (true_terminal_psnr, true_recovery_psnr [N]) and its
                  recovery frames' IoU of each coloured object (true_recovery_object_iou [N, C],
                  object_names [C]: aggregation/objects.py)
  filter.json     encoder, threshold statistics and, for sim demos, the ground-truth evaluation
                  (aggregation/fidelity.py)
  figures/        fidelity.png, similarity_vs_psnr.png (with ground truth)
"""

from __future__ import annotations

import math
import pathlib
import shutil
import time
from typing import Sequence

import numpy as np

from wmdagger_jax import workdir
from wmdagger_jax.aggregation import fidelity, filtering, objects, reproject, rollout, synthesis
from wmdagger_jax.aggregation.corrective import Plan
from wmdagger_jax.data import rlds

D_VIRTUAL_DIR = "d_virtual"
SCORES_FILE = "filter.npz"
REPORT_FILE = "filter.json"
FIGURES_DIR = "figures"


RECOVERY_FRAMES = ("rollout", "mirror")


def recovery_images(frames: np.ndarray, pivot_image: np.ndarray, recovery: str = "rollout") -> np.ndarray:
  """The k frames of a clip's recovery phase, at the poses a'_{k+1} .. a'_2k. frames: [2k, H, W, 3] =
  Î_{1..2k}; pivot_image: the real I_m. 'rollout' (the paper): Î_{k+1} .. Î_2k. 'mirror' (a departure):
  the deviation frames at the same poses in reverse, Î_{k-1} .. Î_1, then I_m itself at a'_2k (the
  recovery retraces the deviation: a'_{k+j} = a'_{k-j}, a'_2k = the pivot pose; corrective.recovery_actions)."""
  k = frames.shape[0] // 2
  if recovery == "rollout":
    return frames[k:]
  if recovery == "mirror":
    return np.concatenate([frames[k - 2::-1] if k >= 2 else frames[:0], np.asarray(pivot_image)[None]])
  raise ValueError(f"synthesis.recovery_frames={recovery!r}; expected one of {RECOVERY_FRAMES}")


def virtual_episode(expert: dict, plan: Plan, row: int, frames: np.ndarray, *, continuation: int,
                    similarity: float, encoder: str, recovery: str = "rollout") -> dict:
  """The D_virtual episode of clip `row` (module docstring). frames: uint8 [2k, H, W, 3] = Î_{1..2k};
  recovery: which frames stand at the recovery poses (`recovery_images`)."""
  k = frames.shape[0] // 2
  m = int(plan.pivot[row])
  syn = np.asarray(plan.actions[row], np.float32)  # a'_{1..2k}
  c = max(0, min(continuation, len(expert["action"]) - 1 - m))
  img = np.concatenate([recovery_images(frames, expert["image"][m], recovery),
                        np.asarray(expert["image"][m + 1:m + 1 + c])])
  pose = np.concatenate([syn[k:, :7], np.asarray(expert["pose"][m + 1:m + 1 + c], np.float32)])
  grip = np.concatenate([syn[k:, 7], np.asarray(expert["gripper"][m + 1:m + 1 + c], np.float32)])
  act = np.concatenate([syn[k + 1:], np.asarray(expert["action"][m:m + 1 + c], np.float32)])
  meta = {"source_episode": int(plan.episode[row]), "pivot": m, "clip": int(row),
          "direction": [float(x) for x in plan.direction[row]],
          "next_motion": [float(x) for x in plan.next_motion[row]],
          "similarity": float(similarity), "encoder": encoder, "num_recovery_frames": int(k),
          "recovery_frames": recovery,
          "step_length": float(plan.step_length)}
  return {"image": img.astype(np.uint8), "pose": pose, "gripper": grip, "action": act,
          "task": expert["task"], "source": "virtual", "camera": expert["camera"],
          "hand_eye": np.asarray(expert["hand_eye"], np.float32), "meta": meta}


def virtual_episodes(demos: Sequence[dict], plan: Plan, frames: np.ndarray, rows=None, *, continuation: int,
                     similarity, encoder: str, recovery: str = "rollout") -> list[dict]:
  """`virtual_episode` of every clip in `rows` (default: all) with frames [N, 2k, H, W, 3] of the
  whole plan and similarity [N] (or one number for every clip)."""
  rows = range(len(plan)) if rows is None else rows
  sim = np.broadcast_to(np.asarray(similarity, np.float64), (len(plan),))
  return [virtual_episode(demos[plan.episode[r]], plan, r, frames[r], continuation=continuation,
                          similarity=float(sim[r]), encoder=encoder, recovery=recovery) for r in rows]


def recovery_source(config) -> str:
  """synthesis.recovery_frames ('rollout' for configs made before the key)."""
  return config.synthesis.get("recovery_frames", "rollout")


def check_similarities(sim, encoder: str) -> None:
  """StageError naming how many clips have a NaN/inf similarity [N] and why."""
  bad = ~np.isfinite(sim)
  if bad.any():
    raise workdir.StageError(
        f"filter: {int(bad.sum())} of {len(sim)} clips have a non-finite similarity (NaN/inf) under the "
        f"{encoder!r} encoder: its embeddings of those clips are not finite (non-finite encoder weights or "
        f"latents). A mean threshold over them is NaN and keeps no clip, which would make WM-DAgger plain BC; "
        f"check filter.encoder / filter.dinov2_weights and the tokenizer stage's outputs")


def check_kept(keep, f) -> None:
  """StageError when the filter keeps fewer than ceil(filter.min_kept_fraction x N) of the N clips."""
  n, kept = len(keep), int(np.sum(keep))
  need = math.ceil(f.min_kept_fraction * n)
  if kept < need:
    raise workdir.StageError(
        f"filter: kept {kept} of {n} clips, fewer than filter.min_kept_fraction={f.min_kept_fraction} x {n} "
        f"= {need} (filter.threshold={f.threshold!r}, filter.value={f.value}): WM-DAgger would train on the "
        f"demos alone, BC under another name. Change filter.threshold / filter.value, or lower "
        f"filter.min_kept_fraction (0 turns the check off)")


def clip_groups(f, demos, plan: Plan):
  """The groups the threshold is computed within (`filter.groups`): None, or each clip's phase bin
  (filtering.phase_groups of its pivot in its demo, `filter.phase_bins` bins)."""
  grouping = f.get("groups", "none")
  if grouping not in filtering.GROUPINGS:
    raise ValueError(f"filter.groups={grouping!r}; expected one of {filtering.GROUPINGS}")
  if grouping == "none":
    return None
  lengths = np.array([len(demos[e]["action"]) for e in plan.episode], np.int64)
  return filtering.phase_groups(plan.pivot, lengths, int(f.phase_bins))


def run_filter(config, demos, synth_dir, out_dir, wm_bundle) -> dict:
  """Filters the clips of the synthesis in synth_dir and writes out_dir (module docstring); returns
  the summary (encoder, threshold statistics, D_virtual's size, and with ground truth the terminal
  PSNR and the precision/recall of the filter used, and the wall seconds of each part: reading the
  shards, the similarities and threshold, writing D_virtual, the ground-truth evaluation).
  wm_bundle() -> (WorldModel, params): called only when the tokenizer encoder or the ground-truth
  evaluation needs it."""
  f, s = config.filter, config.synthesis
  t0 = time.time()
  seconds = {}

  def lap(part: str) -> None:
    nonlocal t0
    seconds[f"{part}_seconds"], t0 = round(time.time() - t0, 2), time.time()

  synth_dir, out_dir = pathlib.Path(synth_dir), pathlib.Path(out_dir)
  plan = Plan.load(synth_dir / synthesis.PLAN_FILE)
  shards = synthesis.read_shards(synth_dir, len(plan), s.shard_size)
  frames = shards["frames"]  # [N, 2k, H, W, 3]
  terminal, real = frames[:, -1], rollout.real_frames(demos, plan.episode, plan.pivot)
  lap("read")
  name = filtering.resolve_encoder(f)
  enc = fidelity.make_encoder(name, config, wm_bundle)
  sim = filtering.similarities(enc, terminal, real, f.batch_size)
  check_similarities(sim, name)
  keep, stats = filtering.filter_clips(sim, f.threshold, quantile=f.quantile, value=f.value,
                                      groups=clip_groups(f, demos, plan))
  check_kept(keep, f)
  lap("similarity")
  truth = (fidelity.per_clip(frames, shards["true_frames"], objects.task_colour_classes(config.sim.task))
           if "true_frames" in shards else {})
  workdir.write_npz(out_dir / SCORES_FILE, similarity=sim, keep=keep, **truth)

  virtual = virtual_episodes(demos, plan, frames, np.flatnonzero(keep), continuation=s.continuation_steps,
                             similarity=sim, encoder=name, recovery=recovery_source(config))
  d_virtual = out_dir / D_VIRTUAL_DIR
  if d_virtual.exists():  # an interrupted earlier attempt: the filter is recomputed whole
    shutil.rmtree(d_virtual)
  if virtual:
    rlds.write_episodes(str(d_virtual), virtual)
  lap("d_virtual")
  summary = {"encoder": name, **stats, "num_virtual_episodes": len(virtual),
             "virtual_frames": int(sum(len(v["image"]) for v in virtual))}
  report = {"summary": summary}
  if "true_frames" in shards:
    clip_objects = ((truth["object_names"], truth["true_recovery_object_iou"])
                    if "true_recovery_object_iou" in truth else None)
    reprojected, composited = reproject.configured_pivots(config, demos, plan, fills=(None, frames))
    lap("reproject")
    report["ground_truth"] = fidelity.ground_truth(config, frames, shards["true_frames"], real, keep, wm_bundle,
                                                   out_dir / FIGURES_DIR, known={name: sim}, clip_objects=clip_objects,
                                                   reprojected=reprojected, composited=composited)
    summary.update(fidelity.summary_of(report["ground_truth"]))
    lap("ground_truth")
  summary.update(seconds)
  workdir.write_json(out_dir / REPORT_FILE, report)
  return summary
