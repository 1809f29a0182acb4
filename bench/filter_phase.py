"""Which clips the consistency filter keeps, by where the pivot lies in its demo and by the deviation's
direction: the kept fraction and mean similarity per bin (issue 15's analysis of the filter).

  python bench/filter_phase.py WORKDIR                       # <WORKDIR>/filter/filter.npz, synthesize/plan.npz
  python bench/filter_phase.py --filter F.npz --plan P.npz   # e.g. a bench/results/ folder's files

A pivot's phase is m / T, T its demo's length, as `filter.groups=phase` bins it. The plans draw pivots
uniformly from [context - 1, T - 1 - continuation] (corrective.pivot_range, synthesis.continuation_steps),
so with hundreds of clips a demo T = the largest pivot planned in it + 1 + continuation; that is what is
used (continuation read from WORKDIR/config.json, or --continuation). Without it (--continuation -1)
the phase is m / (the largest pivot + 1), the pivots' own range. Where filter.npz holds
the clips' PSNR against the simulator (runs on sim demos since 2026-12-20) each bin's mean is printed
too: whether the clips a bin loses are worse, or only scored lower. Per source demo (`demo`) it prints
the same, and the fraction a threshold at the mean within each demo would keep instead of the shared
one, and (`kept_clips`) the truth means over the clips each rule keeps and, where a filter.json beside
filter.npz holds the stage's divergence threshold, how many truly divergent clips (terminal-frame PSNR
against the simulator under it) each keeps. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np

from wmdagger_jax.aggregation import filtering


def phase_table(keep, similarity, episode, pivot, direction, bins: int = 4, truth=None, continuation: int = -1,
                divergence_psnr: float | None = None) -> dict:
  """{"phase": [...], "direction": {...}, "demo": [...], "kept_clips": {...}} of kept fraction / mean
  similarity / clips per bin; with truth ({name: [N]}, e.g. filter.npz's true_terminal_psnr) also each
  one's mean per bin; with divergence_psnr (the filter stage's ground-truth threshold) and
  truth["true_terminal_psnr"], `kept_clips` counts the truly divergent clips each rule keeps."""
  truth = {k: np.asarray(v, np.float64) for k, v in (truth or {}).items()}
  keep, similarity = np.asarray(keep, bool), np.asarray(similarity, np.float64)
  episode, pivot, direction = np.asarray(episode), np.asarray(pivot), np.asarray(direction, np.float64)
  last = {e: pivot[episode == e].max() + 1 + max(continuation, 0) for e in np.unique(episode)}
  which = filtering.phase_groups(pivot, np.array([last[e] for e in episode]), bins)  # the filter's own bins
  edges = np.linspace(0.0, 1.0, bins + 1)

  def row(mask, **label):
    n = int(mask.sum())
    return {**label, "clips": n, "kept_fraction": round(float(keep[mask].mean()), 3) if n else None,
            "similarity_mean": round(float(similarity[mask].mean()), 4) if n else None,
            **{f"{k}_mean": round(float(v[mask].mean()), 3) if n else None for k, v in truth.items()}}

  out = {"clips": int(len(keep)), "kept": int(keep.sum()),
         "phase_of": "the demo (T = last planned pivot + 1 + continuation)" if continuation >= 0 else "the pivots' range",
         "phase": [row(which == b, phase=[round(edges[b], 2), round(edges[b + 1], 2)]) for b in range(bins)],
         "direction": {}}
  # each source demo's clips, and what a threshold of the mean within each demo (filter.groups would
  # need a 'demo' grouping for it) would keep instead of the shared one: the kept clips' truth means
  by_demo, _ = filtering.filter_clips(similarity, "mean", groups=episode)
  rules = (("shared threshold (keep)", keep), ("demo mean threshold", by_demo))
  out["demo"] = [dict(row(episode == e, demo=int(e)),
                      kept_fraction_demo_mean=round(float(by_demo[episode == e].mean()), 3)) for e in np.unique(episode)]
  out["kept_clips"] = {name: {"clips": int(k.sum()), **{f"{t}_mean": round(float(v[k].mean()), 3) if k.any() else None
                                                         for t, v in truth.items()}}
                       for name, k in rules}
  if divergence_psnr is not None and "true_terminal_psnr" in truth:
    bad = truth["true_terminal_psnr"] < float(divergence_psnr)
    out["divergence_psnr"], out["truly_divergent"] = float(divergence_psnr), int(bad.sum())
    for name, k in rules:
      out["kept_clips"][name]["truly_divergent"] = int((k & bad).sum())
  for axis, name in enumerate("xyz"):
    v = direction[:, axis]
    out["direction"][name] = [row((v >= lo) & (v < hi), range=[lo, hi])
                              for lo, hi in ((-1.0, -0.5), (-0.5, 0.0), (0.0, 0.5), (0.5, 1.01))]
  return out


def main(argv=None) -> dict:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("workdir", nargs="?", help="a run directory with complete synthesize and filter stages")
  ap.add_argument("--filter", help="filter.npz (similarity, keep)")
  ap.add_argument("--plan", help="plan.npz (episode, pivot, direction)")
  ap.add_argument("--bins", type=int, default=4)
  ap.add_argument("--continuation", type=int, default=None,
                  help="synthesis.continuation_steps of the run (default: WORKDIR/config.json's; -1: the pivots' range)")
  a = ap.parse_args(argv)
  continuation = a.continuation
  if a.workdir:
    f, p = pathlib.Path(a.workdir) / "filter" / "filter.npz", pathlib.Path(a.workdir) / "synthesize" / "plan.npz"
    cfg = pathlib.Path(a.workdir) / "config.json"
    if continuation is None and cfg.exists():
      continuation = int(json.loads(cfg.read_text())["synthesis"]["continuation_steps"])
  elif a.filter and a.plan:
    f, p = pathlib.Path(a.filter), pathlib.Path(a.plan)
  else:
    ap.error("give WORKDIR, or both --filter and --plan")
  for path in (f, p):
    if not path.exists():
      ap.error(f"{path} does not exist")
  scores, plan = np.load(f), np.load(p)
  if len(scores["keep"]) != len(plan["pivot"]):
    ap.error(f"{f} scores {len(scores['keep'])} clips, {p} plans {len(plan['pivot'])}: not the same synthesis")
  truth = {k: scores[k] for k in ("true_terminal_psnr", "true_recovery_psnr") if k in scores.files}
  if continuation is None:
    ap.error("give --continuation (the run's synthesis.continuation_steps, or -1 for the pivots' range)")
  summary = f.with_name("filter.json")  # the filter stage's ground truth: its divergence threshold
  divergence = (json.loads(summary.read_text()).get("ground_truth", {}).get("divergence_psnr")
                if summary.exists() else None)
  out = phase_table(scores["keep"], scores["similarity"], plan["episode"], plan["pivot"], plan["direction"], a.bins,
                    truth, continuation, divergence)
  print(json.dumps(out))
  return out


if __name__ == "__main__":
  main()
