"""Methods paired on the same closed-loop episodes, within one run or across runs: the evaluate stage
evaluates every method from the same initial states (eval.seed, eval.num_episodes), so two runs with the
same task, seed and episode count can be compared episode by episode as well (their BC rows should then
agree far above chance: printed as a check).

  python bench/paired.py RESULTS.json [RESULTS2.json ...] [--label run1,run2] [--reference LABEL:METHOD]

Each RESULTS.json is an evaluate stage's results.json (WORKDIR/evaluate/results.json, or a copy under
bench/results/). Methods are named LABEL:METHOD (the label defaults to the file's parent folder). Prints
one JSON object: every method against the reference (stats.paired_comparison: episodes only it solves,
only the reference solves, both, neither; the exact McNemar p-value), the episodes that no method
solves, and each run's BC agreement with the first run's BC.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np

from wmdagger_jax import stats


def load_runs(paths, labels=None, field: str = "success", dtype=bool) -> dict[str, np.ndarray]:
  """{"label:method": success flags [n]} of the results files (or each method's `field`, e.g. "length",
  as `dtype`); ValueError when their seed or episode count differ (their episodes would not be the same
  initial states)."""
  labels = labels or [pathlib.Path(p).resolve().parent.name for p in paths]
  if len(labels) != len(paths) or len(set(labels)) != len(labels):
    raise ValueError(f"need one distinct label a results file, got {labels} for {len(paths)} files")
  flags, first = {}, None
  for path, label in zip(paths, labels):
    r = json.loads(pathlib.Path(path).read_text())
    key = (r.get("seed"), r.get("num_episodes"))
    if first is None:
      first = (key, path)
    elif key != first[0]:
      raise ValueError(f"{path}: eval seed / episodes {key} differ from {first[1]}'s {first[0]}: its episodes "
                       "start from other initial states and cannot be paired")
    for m, e in r["methods"].items():
      flags[f"{label}:{m}"] = np.asarray(e[field], dtype)
  return flags


def paired_table(flags: dict[str, np.ndarray], reference: str) -> dict:
  if reference not in flags:
    raise ValueError(f"reference {reference!r} is not among {sorted(flags)}")
  ref = flags[reference]
  runs = sorted({k.split(":", 1)[0] for k in flags}, key=[k.split(":", 1)[0] for k in flags].index)
  first_bc = flags.get(f"{runs[0]}:bc")
  agreement = {r: round(float(np.mean(flags[f"{r}:bc"] == first_bc)), 4) for r in runs
               if first_bc is not None and f"{r}:bc" in flags}
  solved = np.stack(list(flags.values())).any(0)
  return {"reference": reference, "n_episodes": int(len(ref)),
          "success": {k: int(v.sum()) for k, v in flags.items()},
          "paired": {k: stats.paired_comparison(v, ref) for k, v in flags.items() if k != reference},
          "solved_by_none": int((~solved).sum()), "bc_agreement_with_first_run": agreement}


def main(argv=None) -> dict:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("results", nargs="+")
  ap.add_argument("--label", default="", help="comma-separated run labels (default: each file's folder name)")
  ap.add_argument("--reference", default="", help="LABEL:METHOD (default: the first run's bc)")
  a = ap.parse_args(argv)
  labels = [x for x in a.label.split(",") if x] or None
  flags = load_runs(a.results, labels)
  reference = a.reference or f"{next(iter(flags)).split(':', 1)[0]}:bc"
  out = paired_table(flags, reference)
  print(json.dumps(out, indent=1))
  return out


if __name__ == "__main__":
  main()
