"""The report's figures (matplotlib's Figure, never pyplot: the caller's, e.g. a notebook's, backend is
left alone): the main comparison's bar chart and the sweeps' curves with Wilson 95% intervals, and
the frames' fidelity per frame index."""

from __future__ import annotations

import pathlib
from typing import Callable, Iterable

import numpy as np


def comparison_rows(methods: dict, order: Iterable[str]) -> list[str]:
  """The methods of the main comparison in table order: those of `order` first, then the others."""
  return [m for m in order if m in methods] + [m for m in methods if m not in order]


def comparison_figure(methods: dict, order: Iterable[str], label: Callable[[str], str] = str):
  """A bar chart of every method's success rate (%) with its Wilson 95% interval as an asymmetric
  error bar, bars in comparison_rows order, the episode count under each label. Returns the
  matplotlib Figure (no pyplot: the caller's backend is left alone)."""
  from matplotlib.figure import Figure  # lazy: matplotlib's import is slow
  rows = comparison_rows(methods, order)
  y = np.array([100 * methods[m]["success_rate"] for m in rows], float)
  lo = y - np.array([100 * methods[m]["ci95"][0] for m in rows], float)
  hi = np.array([100 * methods[m]["ci95"][1] for m in rows], float) - y
  fig = Figure(figsize=(max(4.0, 1.1 * len(rows) + 1.5), 3.6), dpi=120)
  ax = fig.subplots()
  x = np.arange(len(rows))
  ax.bar(x, y, color=["C2" if m == "wm_dagger" else "C0" for m in rows], width=0.6)
  ax.errorbar(x, y, yerr=[lo, hi], fmt="none", ecolor="black", capsize=4, lw=1.2)
  ax.set_xticks(x, [f"{label(m)}\n(n={methods[m]['n_episodes']})" for m in rows], fontsize=7)
  ax.set_ylabel("Success rate (%)")
  ax.set_ylim(0, 105)
  ax.set_title("Closed-loop success, Wilson 95% intervals", fontsize=9)
  ax.grid(axis="y", alpha=0.3)
  fig.tight_layout()
  return fig


def plot_comparison(methods: dict, path, order: Iterable[str], label: Callable[[str], str] = str) -> pathlib.Path:
  """comparison_figure(methods, order, label) saved as a PNG at path; returns it."""
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  comparison_figure(methods, order, label).savefig(path)
  return path


def plot_sweep(axis: str, sweep: dict, path, *, xlabel: str, label: Callable[[str], str] = str,
               paper: dict | None = None) -> pathlib.Path:
  """Success vs the sweep's x with Wilson 95% intervals as error bars, one line per method (label(m)
  in the legend); x on a log axis for the demos and samples sweeps. paper: {method: {x: %}} (paper.py),
  drawn dashed in the method's colour for the methods of the sweep."""
  import matplotlib  # lazy: matplotlib's import is slow
  from matplotlib.figure import Figure
  fig = Figure(figsize=(5, 3.5), dpi=120)
  ax = fig.subplots()
  ticks = set()
  for m, pts in sweep.items():
    pts = sorted(pts, key=lambda p: p["x"])
    x = np.array([p["x"] for p in pts], float)
    y = np.array([p["success_rate"] for p in pts]) * 100
    lo = y - np.array([p["ci95"][0] for p in pts]) * 100
    hi = np.array([p["ci95"][1] for p in pts]) * 100 - y
    line = ax.errorbar(x, y, yerr=[lo, hi], marker="o", capsize=3, label=label(m))
    ticks |= {p["x"] for p in pts}
    ref = (paper or {}).get(m)
    if ref:
      xr = sorted(ref)
      ax.plot(xr, [ref[v] for v in xr], linestyle="--", marker="s", markersize=3, alpha=0.7,
              color=line.lines[0].get_color(), label=f"{label(m)}, paper")
      ticks |= set(xr)
  ax.set_xlabel(xlabel)
  ax.set_ylabel("Success rate (%)")
  ax.set_ylim(-2, 102)
  if axis in ("demos", "samples"):
    ax.set_xscale("log")
    ax.set_xticks(sorted(ticks))
    ax.get_xaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
  ax.grid(alpha=0.3)
  ax.legend(fontsize=8)
  fig.tight_layout()
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(path)
  return path


def plot_fidelity(ax, sources: dict) -> None:
  """PSNR and SSIM per frame index j, one curve per source ({name: fidelity dict}), on two axes; the
  recovery phase (the frames D_virtual keeps) shaded."""
  for name, fid in sources.items():
    j = np.arange(1, len(fid["psnr_per_frame"]) + 1)
    nan = lambda v: np.asarray([np.nan if x is None else x for x in v], float)  # noqa: E731  (None: not made)
    ax[0].plot(j, nan(fid["psnr_per_frame"]), "o-", ms=3, label=name)
    ax[1].plot(j, nan(fid["ssim_per_frame"]), "o-", ms=3, label=name)
  n = max(len(f["psnr_per_frame"]) for f in sources.values())
  for a in ax:
    a.axvspan(n // 2 + 0.5, n + 0.5, color="0.9", zorder=0)
  ax[0].set(xlabel="frame index j (shaded: recovery)", ylabel="PSNR vs simulator (dB)")
  ax[1].set(xlabel="frame index j", ylabel="SSIM vs simulator")
  ax[0].legend(fontsize=7)
