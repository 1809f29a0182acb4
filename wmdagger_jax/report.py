"""The run's report: `report.json` (docs/DESIGN.md contract) and `report.md` (tables laid out like the
paper's, a bar chart of the main comparison and plots of sweeps with 95% intervals, links to videos).

report.json:
  {"task", "variant", "name", "num_demos", "objects" (pick_place's evaluation object set, else null),
   "num_episodes", "eval_seed",
   "methods": {method: {"success_rate", "ci95": [lo, hi], "successes", "n_episodes", "train": {...}}},
   "stages": {stage: summary of its _stage.json} (tokenizer, world_model, synthesize, filter, ...),
   "sweeps": {"demos" | "samples" | ...: {method: [{"x", "success_rate", "ci95", "n_episodes"}]}},
   "sweep_points": {axis: [x]} (the points the sweep plans, written by `wmdagger_jax.sweep`: a planned
                   point without a cell is "not run" in the table; absent in a run's own report),
   "paired": {"reference": "bc", "methods": {method: stats.paired_comparison(method, reference)}}
             (every method evaluated on the same episodes as the reference; {} without the reference),
   "videos": {"rollouts": {method: [relpath]}, "synthesis": [relpath]}}

`build_report(config, workdir, out_dir)` gathers a run directory's results (rundir.py) into
report.json's dict; `write_report` renders report.md with its plots (plots.py); the videos are H.264
mp4 and GIFs (video.py). Rows are labelled and ordered by the methods registry (methods/).
"""

from __future__ import annotations

import json
import math
import pathlib
import shutil
from typing import Any, Iterable, Sequence

import numpy as np

from wmdagger_jax import config as wm_config
from wmdagger_jax import methods as methods_registry
from wmdagger_jax import paper, plots, stats, video, workdir
from wmdagger_jax.aggregation import synthesis
from wmdagger_jax.rundir import RESULTS_JSON, RunDir

SWEEP_AXES = {"demos": "Expert demonstrations", "samples": "Synthesised samples"}
UPSTREAM = ("collect", "tokenizer", "world_model", "synthesize", "filter", "policy")
FIGURE_SUFFIXES = (".png", ".gif", ".mp4")
TRAIN_FACTS = ("demos", "virtual", "expert_labels", "steps", "samples", "final_loss", "rounds")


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


def _paper_note(setting: str) -> str:
  return (f"Paper: the success rates the WM-DAgger paper reports on its real robot ({setting}; "
          "docs/paper_numbers.md), beside ours for comparison, not measured here.")


def success_table(methods: dict, order: Iterable[str], title: str, paper: tuple[dict, str] = ({}, "")) -> list[str]:
  """A table of the methods in `order` (the main table: also those of no table); paper: ({method: %},
  setting) of paper.reference, a "Paper (%)" column when any row has a paper value."""
  rows = [m for m in order if m in methods] + [m for m in methods if m not in order and title.startswith("Success")]
  if not rows:
    return []
  ref, setting = paper
  with_paper = any(m in ref for m in rows)
  extra = (" Paper (%) |", "---:|") if with_paper else ("", "")
  out = [f"**{title}**", "", "| Method | Success (%) | 95% CI (Wilson) | Episodes | Training data |" + extra[0],
         "|---|---:|---:|---:|---|" + extra[1]]
  for m in rows:
    e = methods[m]
    train = e.get("train", {})
    data = ", ".join(f"{k} {v}" for k, v in train.items() if k in ("demos", "virtual", "expert_labels", "rendered"))
    cell = (f" {ref[m]:.1f} |" if m in ref else " |") if with_paper else ""
    out.append(f"| {methods_registry.label(m)} | {_pct(e['success_rate'])} | {_ci(e)} | {e['n_episodes']} | {data} |"
               + cell)
  return out + (["", _paper_note(setting)] if with_paper else []) + [""]  # a blank line ends the table


def sweep_table(axis: str, sweep: dict, paper: tuple[dict, str] = ({}, ""), planned: Sequence = ()) -> list[str]:
  """Methods as rows, the sweep's x values as columns (the paper's Table 1 / Table 2 layout); paper:
  ({method: {x: %}}, setting) of paper.sweep_reference: under each method the paper reports, a row of
  its numbers, over the union of both x values; planned: the sweep's points, each a column whose
  missing cells read "not run" (any other blank cell: not reported)."""
  ref, setting = paper
  ref = {m: v for m, v in ref.items() if m in sweep}
  planned = set(planned)
  xs = sorted({p["x"] for pts in sweep.values() for p in pts} | {x for v in ref.values() for x in v} | planned,
              key=lambda x: (isinstance(x, str), x))
  unit = {"demos": "-shot"}.get(axis, "")
  out = [f"**Success (%) vs {SWEEP_AXES.get(axis, axis).lower()}** (95% CI in brackets)", "",
         "| Method | " + " | ".join(f"{x}{unit}" for x in xs) + " |", "|---|" + "---:|" * len(xs)]
  for m, pts in sweep.items():
    by_x = {p["x"]: p for p in pts}
    cells = [f"{_pct(by_x[x]['success_rate'])} {_ci(by_x[x])}" if x in by_x else "not run" if x in planned else ""
             for x in xs]
    out.append(f"| {methods_registry.label(m)} | " + " | ".join(cells) + " |")
    if m in ref:
      out.append(f"| {methods_registry.label(m)}, paper | "
                 + " | ".join(f"{ref[m][x]:.1f}" if x in ref[m] else "" for x in xs) + " |")
  return out + (["", _paper_note(setting)] if ref else []) + [""]


FIDELITY_LABELS = {"world_model": "EAC-WM (ours)", "copy_pivot": "copy of I_m (no generation)",
                   "tokenizer": "tokenizer round trip of the truth (ceiling)", "dmd": "DMD-style generator",
                   "reproject": "I_m reprojected through the table (geometry, no learning)",
                   "reproject_wm": "I_m reprojected, the world model in the holes"}


def fidelity_section(fidelity: dict, out_dir) -> list[str]:
  """report.md lines for report.json's "fidelity" ({"sources": {name: fidelity dict}}): a table of
  PSNR / SSIM against the simulator per source and plots/fidelity.png (a curve per source)."""
  sources = (fidelity or {}).get("sources") or {}
  if not sources:
    return []
  from matplotlib.figure import Figure  # lazy: matplotlib's import is slow
  fig = Figure(figsize=(9, 3.2), dpi=110)
  plots.plot_fidelity(fig.subplots(1, 2), {FIDELITY_LABELS.get(k, k): v for k, v in sources.items()})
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
  return out + ["", f"![fidelity]({rel.as_posix()})", ""] + objects_table(sources)


def objects_table(sources: dict) -> list[str]:
  """report.md lines: per source, each coloured object's IoU and missing fraction over the recovery
  frames (aggregation/objects.py; the sources' "objects" entries, absent in runs before it)."""
  with_objects = {k: v["objects"] for k, v in sources.items() if v.get("objects")}
  if not with_objects:
    return []
  names = list(next(iter(with_objects.values())))
  fmt = lambda v: "" if v is None else f"{v:.3f}"  # noqa: E731
  out = ["The scene's coloured objects in the recovery frames (pixels of the object's albedo "
         "chromaticity, aggregation/objects.py): IoU with the simulator's frame, and the fraction of frames "
         "showing the object where the source lost it.", "",
         "| Source | " + " | ".join(f"{n} IoU | {n} missing" for n in names) + " |",
         "|---|" + "---:|" * (2 * len(names))]
  for src, objs in with_objects.items():
    cells = [f"{fmt(objs.get(n, {}).get('iou'))} | {fmt(objs.get(n, {}).get('missing_fraction'))}" for n in names]
    out.append(f"| {FIDELITY_LABELS.get(src, src)} | " + " | ".join(cells) + " |")
  return out + [""]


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
  main = methods_registry.in_table("main")
  task, objects = report.get("task", ""), report.get("objects") or "seen"
  ref = paper.reference(task, report.get("num_demos"), objects)
  lines += success_table(methods, main, "Success rates", paper=ref)
  if methods:
    rel = pathlib.Path("plots") / "success_rates.png"
    plots.plot_comparison(methods, out_dir / rel, main, methods_registry.label)
    lines += [f"![success rates with 95% intervals]({rel.as_posix()})", ""]
  ablation = methods_registry.in_table("ablation")
  if any(m in methods and methods_registry.REGISTRY[m].table == "ablation" for m in ablation):
    # the paper's column only where it reports the ablations themselves (push, 20 demos)
    abl_ref = ref if any(m in ref[0] and methods_registry.REGISTRY[m].table == "ablation" for m in ablation) \
        else ({}, "")
    lines += success_table(methods, ablation, "Ablations", paper=abl_ref)
  lines += paired_table(report.get("paired") or {})
  for axis, sweep in (report.get("sweeps") or {}).items():
    if not sweep:
      continue
    sweep_ref = paper.sweep_reference(axis, task, objects)
    lines += sweep_table(axis, sweep, paper=sweep_ref, planned=(report.get("sweep_points") or {}).get(axis, ()))
    if all(isinstance(p["x"], (int, float)) for pts in sweep.values() for p in pts):
      rel = pathlib.Path("plots") / f"success_vs_{axis}.png"
      plots.plot_sweep(axis, sweep, out_dir / rel, xlabel=SWEEP_AXES.get(axis, axis), label=methods_registry.label,
                       paper=sweep_ref[0])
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
      lines.append(f"- {methods_registry.label(m)} closed-loop rollouts: " + link(paths))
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
  js = workdir.write_json(out_dir / "report.json", report, indent=1)
  md = workdir.write_text(out_dir / "report.md", render_markdown(report, out_dir))
  return js, md


# ----------------------------------------------------------------------------------------------------
# Building report.json from a run directory


def load_sweeps(root, only: dict | None = None) -> dict:
  """{axis: {method: [{"x", "success_rate", "ci95", "n_episodes"}]}} from the evaluations
  DIR/sweeps/<axis>/<x>/evaluate/results.json (x a number, or a name for categorical sweeps; a cell's own
  report.json is not needed: a cell whose stages are all linked from another run has none); only
  ({axis: [x]}): of those axes, only these cells (the ones a sweep checked)."""
  out = {}
  root = pathlib.Path(root) / "sweeps"
  if not root.exists():
    return out
  only = {a: {str(x) for x in xs} for a, xs in (only or {}).items()}
  for axis_dir in sorted(p for p in root.iterdir() if p.is_dir()):
    sweep: dict[str, list] = {}
    for cell in sorted(p for p in axis_dir.iterdir() if (p / "evaluate" / RESULTS_JSON).exists()
                       and (axis_dir.name not in only or p.name in only[axis_dir.name])):
      try:
        x = float(cell.name)
        x = int(x) if x.is_integer() else x
      except ValueError:
        x = cell.name  # a categorical sweep (e.g. tasks): table only, no plot
      for m, r in RunDir(cell).results()["methods"].items():
        e = method_entry(r["success"])
        sweep.setdefault(m, []).append({"x": x, **{k: e[k] for k in ("success_rate", "ci95", "n_episodes")}})
    if sweep:
      out[axis_dir.name] = sweep
  return out


def synthesis_videos(root, out_dir, num: int, log_clip=None) -> list[str]:
  """The first `num` synthesised clips Î_1..Î_2k beside the simulator's frames for the same actions
  (when the synthesize stage stored them), as out_dir/videos/synthesis_<i>.{mp4,gif}; each clip is
  also passed to log_clip(i, frames) when given (TensorBoard / W&B images)."""
  shard = pathlib.Path(root) / "synthesize" / synthesis.SHARDS_DIR / "shard_00000.npz"
  if num <= 0 or not shard.exists():
    return []
  with np.load(shard) as z:
    frames = z["frames"][:num]
    truth = z["true_frames"][:num] if "true_frames" in z.files else None
  out = []
  for i in range(len(frames)):
    clip = frames[i] if truth is None else video.side_by_side(frames[i], truth[i])
    if log_clip is not None:
      log_clip(i, clip)
    for f in video.write_video(clip, out_dir / "videos" / f"synthesis_{i}", fps=4, scale=2):
      out.append(f"videos/{f.name}")
  return out


def load_fidelity(run: RunDir) -> dict:
  """{"sources": {name: fidelity}}: the filter stage's per-frame fidelity of every frame source against
  the simulator (filter/filter.json) and the DMD-style generator's when they exist; {} otherwise."""
  sources = {}
  path = run.root / "filter" / "filter.json"
  if path.exists():
    fid = json.loads(path.read_text()).get("ground_truth", {}).get("fidelity", {})
    sources.update(fid.get("sources") or ({"world_model": fid} if fid else {}))
  dmd = run.dmd_fidelity()
  if dmd is not None:
    sources["dmd"] = dmd
  return {"sources": sources} if sources else {}


def _copy_media(run: RunDir, out_dir: pathlib.Path) -> dict:
  """The rollout videos (evaluate/videos) and the stages' figures, copied under out_dir."""
  media = {"rollouts": {}, "figures": []}
  vid_src = run.root / "evaluate" / "videos"
  if vid_src.exists():
    for f in sorted(vid_src.iterdir()):
      if f.suffix in (".mp4", ".gif") and not f.name.startswith("synthesis_"):
        dst = out_dir / "videos" / f.name
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(f, dst)
        media["rollouts"].setdefault(f.stem.rsplit("_", 1)[0], []).append(f"videos/{f.name}")
  for stage in ("collect", "world_model", "synthesize", "filter"):
    src = run.root / stage
    if not src.exists():
      continue
    for f in sorted(p for p in src.rglob("*") if p.suffix in FIGURE_SUFFIXES and p.is_file()):
      rel = pathlib.Path("figures") / stage / f.relative_to(src)
      (out_dir / rel).parent.mkdir(parents=True, exist_ok=True)
      shutil.copy2(f, out_dir / rel)
      media["figures"].append(rel.as_posix())
  return media


PAIRED_REFERENCE = "bc"


def paired_section(results: dict, reference: str = PAIRED_REFERENCE) -> dict:
  """report.json's "paired": each method against `reference` on the same episodes (evaluate/results.json's
  per-episode flags, one initial state per index for every method: stats.paired_comparison); {} when
  the reference was not evaluated."""
  flags = {m: r["success"] for m, r in results.get("methods", {}).items()}
  if reference not in flags:
    return {}
  return {"reference": reference,
          "methods": {m: stats.paired_comparison(f, flags[reference]) for m, f in flags.items()
                      if m != reference and len(f) == len(flags[reference])}}


def paired_table(paired: dict) -> list[str]:
  """report.md's paired comparisons (empty without them)."""
  if not paired or not paired.get("methods"):
    return []
  ref = methods_registry.label(paired["reference"])
  lines = [f"## Paired with {ref} (the same initial states)", "",
           f"Episodes only this method solves, only {ref} solves, and the exact McNemar p-value of that split "
           "(episodes both solve or both fail say nothing about which is better).", "",
           f"| Method | only this | only {ref} | both | neither | difference | McNemar p |", "|---|---:|---:|---:|---:|---:|---:|"]
  for m, c in paired["methods"].items():
    lines.append(f"| {methods_registry.label(m)} | {c['a_only']} | {c['b_only']} | {c['both']} | {c['neither']} | "
                 f"{100 * c['difference']:+.1f} points | {c['p_value']:.2g} |")
  return lines + [""]


def build_report(config, root, out_dir, log_clip=None, *, sweeps_root=None, sweep_points=None,
                 sweep_cells=None) -> dict:
  """The report.json dict of the run directory `root` (videos/figures copied under out_dir);
  log_clip(i, frames) receives each synthesised-vs-true clip. The sweep tables come from
  sweeps_root/sweeps/ (default root's; sweep_cells: load_sweeps' `only`); sweep_points ({axis: [x]},
  the sweep's plan) is kept as "sweep_points" when given."""
  run, out_dir = RunDir(root), pathlib.Path(out_dir)
  results, train = run.results(), run.policy_facts()
  methods = {}
  for m, r in results["methods"].items():
    keep = {k: v for k, v in train.get(m, {}).items() if k in TRAIN_FACTS}
    methods[m] = method_entry(r["success"], train=keep, mean_length=sum(r["length"]) / max(len(r["length"]), 1))
  stages = {s: run.summary(s) for s in UPSTREAM}
  stages = {s: v for s, v in stages.items() if v}
  stages.pop("policy", None)  # per-method facts are in the method rows
  media = _copy_media(run, out_dir)
  videos = {"rollouts": media["rollouts"], "synthesis": [], "figures": media["figures"]}
  videos["synthesis"] += synthesis_videos(run.root, out_dir, config.eval.num_videos, log_clip=log_clip)
  return {"task": config.sim.task, "variant": config.variant, "name": config.name,
          "num_demos": int(config.data.num_demos), "objects": wm_config.eval_objects(config),
          "num_episodes": results.get("num_episodes"), "eval_seed": results.get("seed"),
          "methods": methods, "paired": paired_section(results), "stages": stages, "fidelity": load_fidelity(run),
          "sweeps": load_sweeps(run.root if sweeps_root is None else sweeps_root, only=sweep_cells), "videos": videos,
          **({"sweep_points": {a: list(v) for a, v in sweep_points.items()}} if sweep_points else {})}


def copy_to_workdir(rep: dict, root, md_dir=None) -> None:
  """DIR/report.json and DIR/report.md (docs/DESIGN.md), the latter (md_dir/report.md, default
  DIR/report/) with its links pointing into DIR/report/."""
  root = pathlib.Path(root)
  workdir.write_json(root / "report.json", rep)
  md = pathlib.Path(md_dir if md_dir is not None else root / "report") / "report.md"
  if not md.exists():
    return
  text = md.read_text()
  for sub in ("plots/", "videos/", "figures/"):
    text = text.replace(f"]({sub}", f"](report/{sub}")
  workdir.write_text(root / "report.md", text)
