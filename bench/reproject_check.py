"""I_m reprojected through the table (aggregation/reproject.py) beside the frames a run saved: the
figures of RESULTS.md's twenty-second session, for a `frames.npz` that `bench/frame_stats.py --save` wrote.

  python bench/reproject_check.py FRAMES.npz PLAN.npz DEMOS_WORKDIR [--plane-z 0.0]

FRAMES.npz: frame_stats.py's --save file (real_pivot [n, H, W, 3], frames_simulator and frames_<source>
[n, k, H, W, 3], the recovery frames of the plan's first n clips); PLAN.npz: that run's synthesize/plan.npz;
DEMOS_WORKDIR: a run directory whose collect/demos give the camera, the hand-eye transform and the gripper
mask (the same scene and camera; the demos need not be the plan's). Prints one JSON object: per source the
mean PSNR against the simulator, its per-frame curve and `objects.object_fidelity` of the scene's objects.
Sources: reproject (the holes inpainted), each saved generator's frames (frames_<source>), reproject_<source>
(the reprojection with that generator's frames in its holes: wm_dagger_reproject's frames for the world
model) and copy_pivot.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from wmdagger_jax.aggregation import objects, reproject, rollout
from wmdagger_jax.data.episodes import shared_camera
from wmdagger_jax.rundir import RunDir


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("frames")
  ap.add_argument("plan")
  ap.add_argument("demos_workdir")
  ap.add_argument("--plane-z", type=float, default=0.0, help="data.table_plane_z: the table's world z, metres")
  ap.add_argument("--task", default="push", help="the sim task whose coloured objects are scored")
  a = ap.parse_args(argv)
  fr, plan = np.load(a.frames), np.load(a.plan)
  sim, real = fr["frames_simulator"], fr["real_pivot"]
  n, k = sim.shape[:2]
  if "pivot_action" not in plan or len(plan["pivot_action"]) < n or plan["actions"].shape[1] != 2 * k:
    raise SystemExit(f"{a.plan}: expected a synthesize/plan.npz of at least {n} clips of 2k = {2 * k} actions")
  if "episode" in fr and not np.array_equal(fr["episode"][:n], plan["episode"][:n]):
    raise SystemExit(f"{a.frames} was saved from another plan than {a.plan} (its clips' episodes differ)")
  demos = RunDir(a.demos_workdir).expert_demos()
  keep = reproject.demos_gripper_mask(demos)
  camera, hand_eye = shared_camera(demos)
  generated = {key[len("frames_"):]: fr[key] for key in fr.files
               if key.startswith("frames_") and key != "frames_simulator"}
  # one pass of the plane maps and the sampling: the holes inpainted, then filled by each generator's frames
  inpainted, *filled = reproject.reproject_clips(real, plan["pivot_action"][:n], plan["actions"][:n, k:], camera,
                                                 hand_eye, a.plane_z, keep, fills=(None, *generated.values()))
  sources = {"reproject": inpainted, **generated}
  sources.update({f"reproject_{name}": frames for name, frames in zip(generated, filled)})
  sources["copy_pivot"] = np.broadcast_to(real[:, None], sim.shape)
  classes = objects.task_colour_classes(a.task)
  out = {"clips": int(n), "recovery_frames": int(k), "gripper_pixels": float(keep.mean())}
  for name, frames in sources.items():
    ps = rollout.psnr(frames, sim)
    out[name] = {"psnr_mean": round(float(ps.mean()), 3), "psnr_per_frame": np.round(ps.mean(axis=0), 2).tolist(),
                 "objects": {c: {"iou": round(o["iou"], 3), "missing": round(o["missing_fraction"], 3)}
                             for c, o in objects.object_fidelity(frames, sim, classes).items()}}
  print(json.dumps(out, indent=1))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
