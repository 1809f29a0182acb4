"""The run's report: `report.json` (docs/design.md contract) and `report.md` (tables laid out like the
paper's, a bar chart of the main comparison and plots of sweeps with 95% intervals, links to videos).

report.json:
  {"task", "variant", "num_episodes",
   "methods": {method: {"success_rate", "ci95": [lo, hi], "successes", "n_episodes", "train": {...}}},
   "stages": {stage: summary of its _stage.json} (tokenizer, world_model, synthesize, filter, ...),
   "sweeps": {"demos" | "samples" | ...: {method: [{"x", "success_rate", "ci95", "n_episodes"}]}},
   "videos": {"rollouts": {method: [relpath]}, "synthesis": [relpath]}}

Plots use matplotlib's Figure (no pyplot); videos are H.264 mp4 (`wmdagger_jax.video`, which browsers,
Colab and GitHub play) and GIFs (Pillow), both headless.
"""

from __future__ import annotations

import json
import math
import pathlib
from typing import Any, Iterable, Sequence

import numpy as np

from wmdagger_jax import stats, video

# Row labels and order of the paper's tables.
LABELS = {"bc": "Standard BC", "dmd": "DMD-style", "wm_dagger": "WM-DAgger (ours)",
          "wm_dagger_no_play": "w/o Play Data", "wm_dagger_no_filter": "w/o Filter",
          "wm_dagger_no_dir": "w/o Dir.", "dagger_oracle": "DAgger (oracle expert)",
          "oracle_wm": "Oracle WM (simulator renders)",
          "oracle_wm_roundtrip": "Oracle WM through the tokenizer (diagnostic)",
          "copy_pivot": "Recovery frames = I_m (diagnostic)"}
MAIN_ORDER = ("bc", "dmd", "wm_dagger", "dagger_oracle", "oracle_wm")
ABLATION_ORDER = ("wm_dagger", "wm_dagger_no_play", "wm_dagger_no_filter", "wm_dagger_no_dir")
SWEEP_AXES = {"demos": "Expert demonstrations", "samples": "Synthesised samples"}


def method_entry(successes: Sequence[bool], **extra) -> dict:
  """report.json's entry of one method from its per-episode success flags."""
  s = stats.success_summary(successes)
  return {**s, **extra}


def validate_report(report: dict) -> dict:
  """Checks the contract; ValueError naming the field."""
  if "methods" not in report or not isinstance(report["methods"], dict):
    raise ValueError("report: field 'methods' must be a dict {method: entry}")
  for m, e in report["methods"].items():
    for k in ("success_rate", "ci95", "n_episodes"):
      if k not in e:
        raise ValueError(f"report: methods.{m} lacks {k!r}")
    lo, hi = e["ci95"]
    if e["n_episodes"] and not (0 <= lo <= e["success_rate"] <= hi <= 1):
      raise ValueError(f"report: methods.{m}: expected 0 <= ci95[0] <= success_rate <= ci95[1] <= 1, got "
                       f"{e['success_rate']} in {e['ci95']}")
  return report


def _pct(x) -> str:
  return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}"


def _ci(e) -> str:
  return f"[{_pct(e['ci95'][0])}, {_pct(e['ci95'][1])}]"


def success_table(methods: dict, order: Iterable[str], title: str) -> list[str]:
  rows = [m for m in order if m in methods] + [m for m in methods if m not in order and title.startswith("Success")]
  if not rows:
    return []
  out = [f"**{title}**", "", "| Method | Success (%) | 95% CI (Wilson) | Episodes | Training data |",
         "|---|---:|---:|---:|---|"]
  for m in rows:
    e = methods[m]
    train = e.get("train", {})
    data = ", ".join(f"{k} {v}" for k, v in train.items() if k in ("demos", "virtual", "expert_labels", "rendered"))
    out.append(f"| {LABELS.get(m, m)} | {_pct(e['success_rate'])} | {_ci(e)} | {e['n_episodes']} | {data} |")
  return out + [""]


def sweep_table(axis: str, sweep: dict) -> list[str]:
  """Methods as rows, the sweep's x values as columns (the paper's Table 1 / Table 2 layout)."""
  xs = sorted({p["x"] for pts in sweep.values() for p in pts}, key=lambda x: (isinstance(x, str), x))
  unit = {"demos": "-shot"}.get(axis, "")
  out = [f"**Success (%) vs {SWEEP_AXES.get(axis, axis).lower()}** (95% CI in brackets)", "",
         "| Method | " + " | ".join(f"{x}{unit}" for x in xs) + " |", "|---|" + "---:|" * len(xs)]
  for m, pts in sweep.items():
    by_x = {p["x"]: p for p in pts}
    cells = [f"{_pct(by_x[x]['success_rate'])} {_ci(by_x[x])}" if x in by_x else "" for x in xs]
    out.append(f"| {LABELS.get(m, m)} | " + " | ".join(cells) + " |")
  return out + [""]


def comparison_rows(methods: dict, order: Iterable[str] = MAIN_ORDER) -> list[str]:
  """The methods of the main comparison in table order: those of `order` first, then the others."""
  return [m for m in order if m in methods] + [m for m in methods if m not in order]


def comparison_figure(methods: dict, order: Iterable[str] = MAIN_ORDER):
  """A bar chart of every method's success rate (%) with its Wilson 95% interval as an asymmetric
  error bar, bars in comparison_rows order, the episode count under each label. Returns the
  matplotlib Figure (no pyplot: the caller's backend is left alone)."""
  from matplotlib.figure import Figure
  rows = comparison_rows(methods, order)
  y = np.array([100 * methods[m]["success_rate"] for m in rows], float)
  lo = y - np.array([100 * methods[m]["ci95"][0] for m in rows], float)
  hi = np.array([100 * methods[m]["ci95"][1] for m in rows], float) - y
  fig = Figure(figsize=(max(4.0, 1.1 * len(rows) + 1.5), 3.6), dpi=120)
  ax = fig.subplots()
  x = np.arange(len(rows))
  ax.bar(x, y, color=["C2" if m == "wm_dagger" else "C0" for m in rows], width=0.6)
  ax.errorbar(x, y, yerr=[lo, hi], fmt="none", ecolor="black", capsize=4, lw=1.2)
  ax.set_xticks(x, [f"{LABELS.get(m, m)}\n(n={methods[m]['n_episodes']})" for m in rows], fontsize=7)
  ax.set_ylabel("Success rate (%)")
  ax.set_ylim(0, 105)
  ax.set_title("Closed-loop success, Wilson 95% intervals", fontsize=9)
  ax.grid(axis="y", alpha=0.3)
  fig.tight_layout()
  return fig


def plot_comparison(methods: dict, path, order: Iterable[str] = MAIN_ORDER) -> pathlib.Path:
  """comparison_figure(methods, order) saved as a PNG at path; returns it."""
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  comparison_figure(methods, order).savefig(path)
  return path


def plot_sweep(axis: str, sweep: dict, path) -> pathlib.Path:
  """Success vs the sweep's x with Wilson 95% intervals as error bars, one line per method."""
  import matplotlib
  from matplotlib.figure import Figure  # no pyplot: the caller's (a notebook's) backend is left alone
  fig = Figure(figsize=(5, 3.5), dpi=120)
  ax = fig.subplots()
  for m, pts in sweep.items():
    pts = sorted(pts, key=lambda p: p["x"])
    x = np.array([p["x"] for p in pts], float)
    y = np.array([p["success_rate"] for p in pts]) * 100
    lo = y - np.array([p["ci95"][0] for p in pts]) * 100
    hi = np.array([p["ci95"][1] for p in pts]) * 100 - y
    ax.errorbar(x, y, yerr=[lo, hi], marker="o", capsize=3, label=LABELS.get(m, m))
  ax.set_xlabel(SWEEP_AXES.get(axis, axis))
  ax.set_ylabel("Success rate (%)")
  ax.set_ylim(-2, 102)
  if axis in ("demos", "samples"):
    ax.set_xscale("log")
    ax.set_xticks(sorted({p["x"] for pts in sweep.values() for p in pts}))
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


FIDELITY_LABELS = {"world_model": "EAC-WM (ours)", "copy_pivot": "copy of I_m (no generation)",
                   "tokenizer": "tokenizer round trip of the truth (ceiling)", "dmd": "DMD-style generator"}


def fidelity_section(fidelity: dict, out_dir) -> list[str]:
  """report.md lines for report.json's "fidelity" ({"sources": {name: fidelity dict}}): a table of
  PSNR / SSIM against the simulator per source and plots/fidelity.png (a curve per source)."""
  sources = (fidelity or {}).get("sources") or {}
  if not sources:
    return []
  from matplotlib.figure import Figure
  fig = Figure(figsize=(9, 3.2), dpi=110)
  plot_fidelity(fig.subplots(1, 2), {FIDELITY_LABELS.get(k, k): v for k, v in sources.items()})
  fig.tight_layout()
  rel = pathlib.Path("plots") / "fidelity.png"
  (out_dir / rel).parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(out_dir / rel)
  out = ["## Synthesised frames against the simulator", "",
         "The same corrective plans; PSNR (dB) / SSIM of each source's frames against the simulator's own "
         "rendering of the same actions from the same state. Recovery = frames k+1..2k (the frames D_virtual "
         "keeps).", "", "| Source | frame 1 | frame 2k | recovery mean PSNR | recovery mean SSIM |",
         "|---|---:|---:|---:|---:|"]
  fmt = lambda v: "" if v is None else f"{v:.2f}"  # noqa: E731
  for name, f in sources.items():
    ps = f["psnr_per_frame"]
    out.append(f"| {FIDELITY_LABELS.get(name, name)} | {fmt(ps[0])} | {fmt(ps[-1])} | "
               f"{fmt(f.get('recovery_psnr_mean'))} | {f.get('recovery_ssim_mean', float('nan')):.3f} |")
  return out + ["", f"![fidelity]({rel.as_posix()})", ""]


def _scalars(d: Any, prefix: str = "") -> dict:
  """Flattened scalar leaves of a nested summary (lists of numbers shown short)."""
  out = {}
  if isinstance(d, dict):
    for k, v in d.items():
      out.update(_scalars(v, f"{prefix}{k}."))
  elif isinstance(d, (int, float, str, bool)) and d is not None:
    out[prefix[:-1]] = d
  return out


def stage_table(name: str, summary: dict) -> list[str]:
  flat = _scalars(summary)
  if not flat:
    return []
  out = [f"**{name}**", "", "| Statistic | Value |", "|---|---:|"]
  for k, v in flat.items():
    out.append(f"| {k} | {v:.4g} |" if isinstance(v, float) else f"| {k} | {v} |")
  return out + [""]


def render_markdown(report: dict, out_dir) -> str:
  """report.md's text; plots are written under out_dir/plots/."""
  validate_report(report)
  out_dir = pathlib.Path(out_dir)
  methods = report["methods"]
  n = report.get("num_episodes")
  lines = [f"# WM-DAgger report: {report.get('task', '?')} ({report.get('variant', '?')})", ""]
  if n:
    lines += [f"Closed-loop evaluation in the simulator: {n} episodes per method from the same fixed initial "
              "states (eval.seed); success rates with Wilson 95% intervals.", ""]
  lines += success_table(methods, MAIN_ORDER, "Success rates")
  if methods:
    rel = pathlib.Path("plots") / "success_rates.png"
    plot_comparison(methods, out_dir / rel)
    lines += [f"![success rates with 95% intervals]({rel.as_posix()})", ""]
  if any(m in methods for m in ABLATION_ORDER[1:]):
    lines += success_table(methods, ABLATION_ORDER, "Ablations")
  for axis, sweep in (report.get("sweeps") or {}).items():
    if not sweep:
      continue
    lines += sweep_table(axis, sweep)
    if all(isinstance(p["x"], (int, float)) for pts in sweep.values() for p in pts):
      rel = pathlib.Path("plots") / f"success_vs_{axis}.png"
      plot_sweep(axis, sweep, out_dir / rel)
      lines += [f"![success vs {axis}]({rel.as_posix()})", ""]
  lines += fidelity_section(report.get("fidelity"), out_dir)
  stages = report.get("stages") or {}
  if stages:
    lines += ["## Upstream stages", ""]
    for name in ("collect", "tokenizer", "world_model", "synthesize", "filter"):
      if name in stages:
        lines += stage_table(name, stages[name])
  videos = report.get("videos") or {}
  link = lambda paths: ", ".join(f"[{pathlib.Path(p).name}]({p})" for p in paths)
  if videos.get("rollouts") or videos.get("synthesis") or videos.get("figures"):
    lines += ["## Videos and figures", ""]
    for m, paths in (videos.get("rollouts") or {}).items():
      lines.append(f"- {LABELS.get(m, m)} closed-loop rollouts: " + link(paths))
    if videos.get("synthesis"):
      lines.append("- synthesised clips (left: world model; right: the simulator's frames for the same actions): "
                   + link(videos["synthesis"]))
    if videos.get("figures"):
      lines.append("- stage figures and videos: " + link(videos["figures"]))
    lines.append("")
  return "\n".join(lines)


def write_report(report: dict, out_dir) -> tuple[pathlib.Path, pathlib.Path]:
  """Writes out_dir/report.json and out_dir/report.md (+ plots); returns their paths."""
  out_dir = pathlib.Path(out_dir)
  out_dir.mkdir(parents=True, exist_ok=True)
  validate_report(report)
  js = out_dir / "report.json"
  js.write_text(json.dumps(report, indent=1, sort_keys=True, default=lambda o: o.tolist()))
  md = out_dir / "report.md"
  md.write_text(render_markdown(report, out_dir))
  return js, md


# ----------------------------------------------------------------------------------------------------
# Videos


def write_video(frames, path, fps: int = 10, scale: int = 1) -> list[pathlib.Path]:
  """frames uint8 [T, H, W, 3] (RGB) -> path.mp4 (H.264, yuv420p) and path.gif (Pillow); returns both.
  scale: integer upscaling (pixel repetition) of small simulator frames."""
  from PIL import Image
  frames = np.asarray(frames)
  if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
    raise ValueError(f"write_video expects uint8 frames [T, H, W, 3], got {frames.dtype} {frames.shape}")
  if scale > 1:
    frames = frames.repeat(scale, axis=1).repeat(scale, axis=2)
  path = pathlib.Path(path).with_suffix("")
  path.parent.mkdir(parents=True, exist_ok=True)
  mp4, gif = path.with_suffix(".mp4"), path.with_suffix(".gif")
  imgs = [Image.fromarray(f) for f in frames]
  imgs[0].save(gif, save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0)
  try:
    video.write_mp4(frames, mp4, fps=fps)
  except ImportError as e:  # an environment without imageio-ffmpeg (a declared dependency): GIF only
    _warn_once(f"{e}; writing GIFs only")
    return [gif]
  return [mp4, gif]


_WARNED: set = set()


def _warn_once(msg: str) -> None:
  if msg not in _WARNED:
    _WARNED.add(msg)
    print(f"warning: {msg}")


def side_by_side(*clips, gap: int = 2):
  """Clips uint8 [T, H, W, 3] (same T, H) -> one clip with the frames side by side, white gaps."""
  clips = [np.asarray(c) for c in clips]
  T, H = clips[0].shape[:2]
  sep = np.full((T, H, gap, 3), 255, np.uint8)
  parts = []
  for i, c in enumerate(clips):
    if c.shape[:2] != (T, H):
      raise ValueError(f"clip {i} has shape {c.shape}, expected [T={T}, H={H}, ...]")
    parts += ([sep] if i else []) + [c]
  return np.concatenate(parts, axis=2)
