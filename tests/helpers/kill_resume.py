"""kill -9 at five points of the tiny pipeline, each followed by a resume, against an uninterrupted run.

  python tests/helpers/kill_resume.py --out /tmp/kill_resume [--keep]

Runs `python -m wmdagger_jax.train --config configs/push.py:tiny` with shortened budgets (OVERRIDES)
twice with the same seed: once uninterrupted (workdir <out>/clean), once (<out>/killed) killed with
SIGKILL at each of KILL_POINTS in turn (the moment a path appears in the workdir, polled every 0.1 s),
re-running the same command after each kill, the last time to the end. Compares the evaluation
(every episode's success flag per method, evaluate/results.json), the report's success counts, the
stages' summaries (_stage.json, timings dropped), the saved weights (tokenizer, world model, every
policy: array by array) and the synthesis/filter arrays, and prints/writes a JSON verdict
(<out>/kill_resume.json). Exit 0 when the reports are equal and every kill landed in its stage.
`--compare-only` recomputes the verdict from the workdirs a `--keep` run left.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[2]
OVERRIDES = ["--config.data.play_steps=600", "--config.tokenizer.steps=60", "--config.world_model.steps=40",
             "--config.synthesis.num_samples=32", "--config.policy.steps=120", "--config.eval.num_episodes=16",
             "--config.eval.num_videos=0", "--config.run.progress=False"]
# (name, glob under the workdir whose appearance triggers the kill)
KILL_POINTS = [
    ("collect: demos written, play data not yet", "collect.partial/demos/round_000"),
    ("tokenizer: after its first checkpoint", "tokenizer.partial/checkpoints/[0-9]*/commit_success.txt"),
    ("world_model: after its first checkpoint", "world_model.partial/checkpoints/[0-9]*/commit_success.txt"),
    ("synthesize: plan written, clips not yet", "synthesize.partial/plan.npz"),
    ("policy: bc's first checkpoint", "policy.partial/bc/ckpt/[0-9]*/commit_success.txt"),
]


def _is_timing(key: str) -> bool:
  """Summary keys that measure time (they differ between any two runs): *seconds*, *_per_s, finished_at."""
  return "seconds" in key or key.endswith("_per_s") or key == "finished_at"


def command(workdir) -> list[str]:
  return [sys.executable, "-m", "wmdagger_jax.train", "--config", str(ROOT / "configs/push.py:tiny"),
          "--workdir", str(workdir), *OVERRIDES]


def run_once(workdir, log, trigger: str | None = None) -> dict:
  """Runs the pipeline; with `trigger`, SIGKILLs it when workdir/trigger matches. Returns facts."""
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  t0 = time.time()
  with open(log, "a") as f:
    f.write(f"\n===== {' '.join(command(workdir))} (kill at {trigger})\n")
    f.flush()
    proc = subprocess.Popen(command(workdir), cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT)
    killed = False
    while proc.poll() is None:
      if trigger and [m for m in glob.glob(str(pathlib.Path(workdir) / trigger)) if "orbax-checkpoint-tmp" not in m]:
        proc.send_signal(signal.SIGKILL)
        killed = True
        break
      time.sleep(0.1)
    rc = proc.wait()
  return {"trigger": trigger, "killed": killed, "rc": rc, "wall_s": round(time.time() - t0, 1)}


def outcome(workdir) -> dict:
  wd = pathlib.Path(workdir)
  results = json.loads((wd / "evaluate" / "results.json").read_text())
  report = json.loads((wd / "report.json").read_text())
  summaries = {}
  for marker in sorted(wd.glob("*/_stage.json")):
    rec = json.loads(marker.read_text())
    summaries[rec["stage"]] = _drop_timing(rec.get("summary", {}))
  return {"success": {m: r["success"] for m, r in results["methods"].items()},
          "report": {m: {"successes": e["successes"], "n_episodes": e["n_episodes"]}
                     for m, e in report["methods"].items()},
          "summaries": summaries}


def same_arrays(a, b) -> dict:
  """{artifact: equal?} for the weights (orbax params/) and the npz arrays of two run directories."""
  import jax
  import numpy as np
  import orbax.checkpoint as ocp
  out = {}
  for d in sorted(pathlib.Path(a).glob("**/params")):
    rel = d.relative_to(a)
    x, y = (jax.tree.leaves(ocp.StandardCheckpointer().restore(pathlib.Path(r, rel).absolute())) for r in (a, b))
    out[str(rel)] = len(x) == len(y) and all(np.array_equal(np.asarray(u), np.asarray(v)) for u, v in zip(x, y))
  for f in sorted(pathlib.Path(a).glob("*/**/*.npz")):
    rel = f.relative_to(a)
    with np.load(f) as x, np.load(pathlib.Path(b, rel)) as y:
      out[str(rel)] = x.files == y.files and all(np.array_equal(x[k], y[k]) for k in x.files)
  return out


def _drop_timing(o):
  if isinstance(o, dict):
    return {k: _drop_timing(v) for k, v in o.items() if not _is_timing(k)}
  if isinstance(o, list):
    return [_drop_timing(v) for v in o]
  return o


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--out", required=True)
  p.add_argument("--keep", action="store_true", help="keep the two workdirs")
  p.add_argument("--compare-only", action="store_true", help="only recompute the verdict of a --keep run")
  a = p.parse_args(argv)
  out = pathlib.Path(a.out)
  out.mkdir(parents=True, exist_ok=True)
  log = out / "kill_resume.log"
  if a.compare_only:
    runs = json.loads((out / "kill_resume.json").read_text())["runs"]
  else:
    for d in ("clean", "killed"):
      shutil.rmtree(out / d, ignore_errors=True)
    runs = [run_once(out / "clean", log)]
    for name, trigger in KILL_POINTS:
      runs.append({"point": name, **run_once(out / "killed", log, trigger)})
    runs.append({"point": "final resume", **run_once(out / "killed", log)})
  clean, killed = outcome(out / "clean"), outcome(out / "killed")
  arrays = same_arrays(out / "clean", out / "killed")
  stale = sum(line.count("taking over the lock") for line in log.read_text().splitlines())
  verdict = {
      "runs": runs, "clean": clean["report"], "killed": killed["report"],
      "same_report": clean["report"] == killed["report"],
      "same_episode_flags": clean["success"] == killed["success"],
      "same_stage_summaries": clean["summaries"] == killed["summaries"],
      "differing_summaries": sorted(k for k in set(clean["summaries"]) | set(killed["summaries"])
                                    if clean["summaries"].get(k) != killed["summaries"].get(k)),
      "same_arrays": all(arrays.values()), "arrays": arrays,
      "every_kill_landed": all(r["killed"] for r in runs[1:-1]), "stale_locks_taken_over": stale}
  print(json.dumps(verdict, indent=1))
  (out / "kill_resume.json").write_text(json.dumps(verdict, indent=1))
  if not a.keep:
    for d in ("clean", "killed"):
      shutil.rmtree(out / d, ignore_errors=True)
  ok = verdict["same_report"] and verdict["same_episode_flags"] and verdict["every_kill_landed"]
  return 0 if ok and runs[0]["rc"] == 0 and runs[-1]["rc"] == 0 else 1


if __name__ == "__main__":
  sys.exit(main())
