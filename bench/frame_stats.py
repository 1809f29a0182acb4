"""What else than PSNR tells two sources of recovery frames apart (issue 15: the DMD-style generator's
frames train a policy as good as the simulator's, the world model's 10-14 points worse, at equal PSNR).

  python bench/frame_stats.py WORKDIR [--clips 512] [--no-dmd]
  python bench/frame_stats.py --from-npz FRAMES.npz [--task push]

For the recovery frames Î_{k+1..2k} of the first `--clips` clips of WORKDIR's synthesis, against the
simulator's frames of the same clips (synthesize/shards' true_frames: a run with synthesis.ground_truth),
per source: the world model (the shards' frames), the DMD-style generator (its frames generated again
from policy/dmd_generator for the same plans, as the policy stage made them, when that generator is
there and --no-dmd is not given), copies of I_m, the simulator itself, and the frames
synthesis.recovery_frames='mirror' would put there (the world model's and the simulator's deviation
frames in reverse, then I_m: "*_mirror"); under "deviation", the world model's deviation frames Î_1..Î_k
against the simulator's (the DMD-style generator makes none: its deviation entries are I_m itself). Per frame j:
  psnr              against the simulator's frame (rollout.psnr)
  sharpness         the frame's Laplacian energy (mean squared 3x3 Laplacian of its grey image) over
                    the simulator frame's: below 1 = blurrier than the truth
  error_correlation Pearson correlation of the error (frame - truth, grey) of frame j with that of
                    frame j + 1 of the same clip: near 1 = one error shared by the clip's frames (one
                    draw), near 0 = independent errors
  objects           per coloured object of the scene (aggregation/objects.py: the bag and the target
                    zone on push), IoU with the simulator's frame, the fraction of frames where the
                    source lost it, centroid error (px), area ratio
Prints one JSON object ({source: {per-frame lists, and their means}}).

  --save PATH.npz [--save-clips 48]   also writes, compressed, for a look at the frames where they came
                                      from (the GPU's files come back here): every clip's episode, pivot
                                      and deviation direction, per source (world_model, dmd when
                                      generated) its per-clip per-frame PSNR `psnr_<source>` [N, k] over
                                      all --clips clips, and the first --save-clips clips' recovery
                                      frames `frames_<source>` [S, k, H, W, 3] beside the simulator's
                                      (`frames_simulator`) and I_m (`real_pivot` [S, H, W, 3]); about
                                      30 kB a clip a source at 64 px and k = 4, compressed; and
                                      the run's sim task
  --from-npz PATH                     the same figures for the frames of a file --save wrote (the
                                      saved clips only: every source there, copies of I_m, the
                                      simulator); the task from the file (older files: --task); and
                                      per generated source "terminal_consistency": whether scores of
                                      the terminal frame against I_m rank the clips by their objects'
                                      IoU over the recovery frames (`terminal_consistency`)
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np

GREY = np.array([0.299, 0.587, 0.114])


def grey(frames: np.ndarray) -> np.ndarray:
  """float64 [..., H, W] of uint8 [..., H, W, 3] (ITU-R 601 luma)."""
  return np.asarray(frames, np.float64) @ GREY


def laplacian_energy(frames: np.ndarray) -> np.ndarray:
  """[...] mean squared 3x3 Laplacian (4-neighbour, the interior pixels) of each grey frame."""
  g = grey(frames)
  lap = (g[..., :-2, 1:-1] + g[..., 2:, 1:-1] + g[..., 1:-1, :-2] + g[..., 1:-1, 2:] - 4.0 * g[..., 1:-1, 1:-1])
  return (lap ** 2).mean(axis=(-2, -1))


def error_correlation(frames: np.ndarray, truth: np.ndarray) -> np.ndarray:
  """[N, F - 1] Pearson correlation between the grey errors of frames j and j + 1 of each clip
  (frames, truth: uint8 [N, F, H, W, 3]); 0 where either error is constant."""
  e = grey(frames) - grey(truth)
  e = e.reshape(e.shape[:2] + (-1,))
  e = e - e.mean(-1, keepdims=True)
  a, b = e[:, :-1], e[:, 1:]
  den = np.sqrt((a ** 2).sum(-1) * (b ** 2).sum(-1))
  return np.where(den > 0, (a * b).sum(-1) / np.maximum(den, 1e-300), 0.0)


def frame_stats(frames: np.ndarray, truth: np.ndarray, classes=None) -> dict:
  """The module docstring's figures of `frames` against `truth` (uint8 [N, F, H, W, 3], F recovery
  frames); "objects" only with the scene's objects.ColourClasses."""
  from wmdagger_jax.aggregation import objects, rollout
  if frames.shape != truth.shape:
    raise ValueError(f"frames {frames.shape} and truth {truth.shape} differ in shape")
  psnr = rollout.psnr(frames, truth).mean(0)
  sharp = (laplacian_energy(frames) / np.maximum(laplacian_energy(truth), 1e-12)).mean(0)
  corr = error_correlation(frames, truth).mean(0)
  r = lambda v: [round(float(x), 4) for x in v]  # noqa: E731
  out = {"psnr_per_frame": r(psnr), "sharpness_per_frame": r(sharp), "error_correlation_per_pair": r(corr),
         "psnr_mean": round(float(psnr.mean()), 3), "sharpness_mean": round(float(sharp.mean()), 4),
         "error_correlation_mean": round(float(corr.mean()), 4) if corr.size else None}
  if classes is not None:
    out["objects"] = objects.object_fidelity(frames, truth, classes)
  return out


def mirrored(frames: np.ndarray, real: np.ndarray) -> np.ndarray:
  """[N, k, ...] the frames synthesis.recovery_frames='mirror' puts at the recovery poses
  (aggregation/virtual.recovery_images) of clips frames [N, 2k, ...] with real pivot frames [N, ...]."""
  from wmdagger_jax.aggregation import virtual
  return np.stack([virtual.recovery_images(f, r, "mirror") for f, r in zip(frames, real)])


def dmd_frames(run, config, demos, plan) -> np.ndarray | None:
  """The DMD-style generator's frames [N, 2k, ...] for `plan`, as the policy stage generates them
  (methods/dmd); None when the run has no trained generator."""
  from wmdagger_jax.baselines import dmd
  from wmdagger_jax.training import world_model as world_model_lib
  gdir = run.root / "policy" / dmd.GENERATOR_DIR
  if not (gdir / world_model_lib.META_FILE).exists():
    return None
  return dmd.plan_frames(config, gdir, run.stage_dir("tokenizer"), demos, plan)


def save_frames(path, plan, real: np.ndarray, truth: np.ndarray, sources: dict, keep: int, task: str = "") -> dict:
  """Writes the module docstring's --save arrays (np.savez_compressed) for `plan`'s N clips: real [N, H,
  W, 3] their I_m, truth [N, k, H, W, 3] the simulator's recovery frames, sources {name: frames [N, k,
  H, W, 3]}; the frames of the first `keep` clips only. Returns {"path", "clips", "frames_saved"}."""
  from wmdagger_jax.aggregation import rollout
  keep = int(min(keep, len(truth)))
  arrays = {"episode": np.asarray(plan.episode), "pivot": np.asarray(plan.pivot),
            "direction": np.asarray(plan.direction, np.float32),
            "frames_simulator": truth[:keep], "real_pivot": real[:keep], "task": np.asarray(task)}
  for name, frames in sources.items():
    if frames.shape != truth.shape:
      raise ValueError(f"{name}'s frames {frames.shape} and the simulator's {truth.shape} differ in shape")
    arrays[f"psnr_{name}"] = rollout.psnr(frames, truth).astype(np.float32)
    arrays[f"frames_{name}"] = frames[:keep]
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  np.savez_compressed(path, **arrays)
  return {"path": str(path), "clips": int(len(truth)), "frames_saved": keep}


def head(plan, n: int):
  """The plan's first n clips (a Plan of its per-clip rows [:n])."""
  import dataclasses
  rows = {f.name: getattr(plan, f.name)[:n] for f in dataclasses.fields(plan)
          if np.ndim(getattr(plan, f.name)) and len(getattr(plan, f.name)) == len(plan)}
  return dataclasses.replace(plan, **rows)


def terminal_consistency(frames: np.ndarray, real: np.ndarray, truth: np.ndarray, classes) -> dict:
  """Whether a consistency score of the clip's terminal frame against I_m (what the paper's filter looks
  at) ranks the clips by where their objects went over the recovery frames: per object of `classes`,
  Spearman's rho of the clip's mean IoU against the simulator (`objects.per_clip_iou`) with
    object_iou  the terminal frame's IoU of that object against I_m's
    neg_mse     minus the terminal frame's pixel MSE against I_m
  frames, truth [N, F, H, W, 3] uint8, real [N, H, W, 3]; None where undefined (fewer than 3 clips,
  or a constant score)."""
  from wmdagger_jax.aggregation import fidelity, objects
  clip = objects.per_clip_iou(frames, truth, classes)
  term = objects.per_clip_iou(frames[:, -1:], real[:, None], classes)
  neg_mse = -((frames[:, -1].astype(np.float64) - real.astype(np.float64)) ** 2).mean(axis=(1, 2, 3))
  return {name: {"object_iou": fidelity.spearman(term[:, j], clip[:, j]),
                 "neg_mse": fidelity.spearman(neg_mse, clip[:, j])}
          for j, name in enumerate(classes.names)}


def from_npz(path, task: str = "") -> dict:
  """The module docstring's figures of the clips a --save file holds: every `frames_<source>` and copies
  of I_m against `frames_simulator`, the objects of the file's task (or `task`, for files without one)."""
  from wmdagger_jax.aggregation import objects
  with np.load(path) as z:
    arrays = {k: z[k] for k in z.files}
  name = str(arrays["task"]) if "task" in arrays and str(arrays["task"]) else task
  if not name:
    raise SystemExit(f"{path}: the file names no sim task (written before it did): give --task")
  classes = objects.task_colour_classes(name)
  truth = arrays["frames_simulator"]
  sources = {k[len("frames_"):]: v for k, v in arrays.items() if k.startswith("frames_") and k != "frames_simulator"}
  sources["copy_pivot"] = np.ascontiguousarray(np.broadcast_to(arrays["real_pivot"][:, None], truth.shape))
  return {"from_npz": str(path), "task": name, "clips": int(len(truth)), "recovery_frames": int(truth.shape[1]),
          "sources": {k: frame_stats(v, truth, classes) for k, v in sources.items()},
          "terminal_consistency": {k: terminal_consistency(v, arrays["real_pivot"], truth, classes)
                                   for k, v in sources.items() if k != "copy_pivot"}}


def main(argv=None) -> dict:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("workdir", nargs="?", default="",
                  help="a run directory with a complete synthesize stage run with ground truth")
  ap.add_argument("--clips", type=int, default=512, help="the first this many clips of the plan")
  ap.add_argument("--no-dmd", action="store_true", help="do not generate the DMD-style generator's frames")
  ap.add_argument("--save", default="", help="also write per-clip PSNRs and some clips' frames to this .npz")
  ap.add_argument("--save-clips", type=int, default=48, help="with --save: the first this many clips' frames")
  ap.add_argument("--from-npz", default="", help="the figures of a file --save wrote, instead of a run")
  ap.add_argument("--task", default="", help="with --from-npz: the sim task, for files that name none")
  a = ap.parse_args(argv)
  if bool(a.workdir) == bool(a.from_npz):
    raise SystemExit("give a run directory or --from-npz FILE (one of them)")
  if a.from_npz:
    if not pathlib.Path(a.from_npz).is_file():
      raise SystemExit(f"--from-npz {a.from_npz!r}: no such file")
    out = from_npz(a.from_npz, a.task)
    print(json.dumps(out, indent=1))
    return out
  if a.save and not a.save.endswith(".npz"):
    raise SystemExit(f"--save {a.save!r}: expected a path ending in .npz")
  if a.save_clips < 0:
    raise SystemExit(f"--save-clips {a.save_clips}: expected a count >= 0")
  import ml_collections
  from wmdagger_jax.aggregation import objects, rollout
  from wmdagger_jax.rundir import RunDir
  root = pathlib.Path(a.workdir)
  if not (root / "config.json").exists():
    raise SystemExit(f"{root}: no config.json: not a run directory (python -m wmdagger_jax.train --workdir ...)")
  config = ml_collections.ConfigDict(json.loads((root / "config.json").read_text()))
  run = RunDir(root, reader="bench/frame_stats.py")
  shards = run.shards(config.synthesis.shard_size)
  if "true_frames" not in shards:
    raise SystemExit(f"{root}: the synthesis holds no simulator frames (synthesis.ground_truth was off)")
  plan = head(run.plan(), a.clips)
  n, k = len(plan), plan.deviation_steps
  wm, sim = shards["frames"][:n], shards["true_frames"][:n]
  truth = sim[:, k:]
  demos = run.demos()
  real = rollout.real_frames(demos, plan.episode, plan.pivot)
  classes = objects.task_colour_classes(config.sim.task)
  out = {"workdir": str(root), "clips": int(n), "recovery_frames": int(k), "sources": {
      "world_model": frame_stats(wm[:, k:], truth, classes),
      "world_model_mirror": frame_stats(mirrored(wm, real), truth, classes),
      "copy_pivot": frame_stats(np.ascontiguousarray(np.broadcast_to(real[:, None], truth.shape)), truth, classes),
      "simulator": frame_stats(truth, truth),
      "simulator_mirror": frame_stats(mirrored(sim, real), truth, classes)},
      "deviation": {"world_model": frame_stats(wm[:, :k], sim[:, :k], classes)}}
  saved = {"world_model": wm[:, k:]}
  if not a.no_dmd:
    frames = dmd_frames(run, config, demos, plan)
    if frames is not None:
      out["sources"]["dmd"] = frame_stats(frames[:, k:], truth, classes)
      saved["dmd"] = frames[:, k:]
  if a.save:
    out["saved"] = save_frames(a.save, plan, real, truth, saved, a.save_clips, config.sim.task)
  print(json.dumps(out, indent=1))
  return out


if __name__ == "__main__":
  main()
