"""Stage `report`: DIR/report/{report.json, report.md, plots/, videos/} and a copy of report.json and
report.md at DIR/ (docs/design.md: `DIR/report.json`).

Inputs: evaluate/results.json (per-method success flags), policy/methods.json (training-set facts),
the `_stage.json` summaries of every completed upstream stage (world-model fidelity, filter
statistics, ...), evaluate/videos (rollouts) and the world-model / filter figures and sample clips.
Sweeps: if `DIR/sweeps/<axis>/<value>/report.json` files exist (written by `wmdagger_jax.sweep`), they
become the report's sweep tables and plots (success vs demos / vs samples).
"""

from __future__ import annotations

import json
import pathlib
import shutil

from wmdagger_jax import pipeline
from wmdagger_jax import report as wm_report

UPSTREAM = ("collect", "tokenizer", "world_model", "synthesize", "filter", "policy")
FIGURE_SUFFIXES = (".png", ".gif", ".mp4")


def _summary(workdir: pathlib.Path, stage: str) -> dict | None:
  status = pipeline.stage_status(workdir, stage)
  return None if status is None else status.get("summary", {})


def load_sweeps(workdir) -> dict:
  """{axis: {method: [{"x", "success_rate", "ci95", "n_episodes", "successes"}]}} from
  DIR/sweeps/<axis>/<x>/report.json (x a number, or a name for categorical sweeps)."""
  out = {}
  root = pathlib.Path(workdir) / "sweeps"
  if not root.exists():
    return out
  for axis_dir in sorted(p for p in root.iterdir() if p.is_dir()):
    sweep: dict[str, list] = {}
    for cell in sorted(p for p in axis_dir.iterdir() if (p / "report.json").exists()):
      try:
        x = float(cell.name)
        x = int(x) if x.is_integer() else x
      except ValueError:
        x = cell.name  # a categorical sweep (e.g. tasks): table only, no plot
      rep = json.loads((cell / "report.json").read_text())
      for m, e in rep.get("methods", {}).items():
        sweep.setdefault(m, []).append({"x": x, **{k: e[k] for k in ("success_rate", "ci95", "n_episodes")}})
    if sweep:
      out[axis_dir.name] = sweep
  return out


def synthesis_videos(workdir, out_dir, num: int, log_clip=None) -> list[str]:
  """The first `num` synthesised clips Î_1..Î_2k beside the simulator's frames for the same actions
  (when the synthesize stage stored them), as out_dir/videos/synthesis_<i>.{mp4,gif}; each clip is
  also passed to log_clip(i, frames) when given (TensorBoard / W&B images)."""
  import numpy as np
  shard = pathlib.Path(workdir) / "synthesize" / "shards" / "shard_00000.npz"
  if num <= 0 or not shard.exists():
    return []
  with np.load(shard) as z:
    frames = z["frames"][:num]
    truth = z["true_frames"][:num] if "true_frames" in z.files else None
  out = []
  for i in range(len(frames)):
    clip = frames[i] if truth is None else wm_report.side_by_side(frames[i], truth[i])
    if log_clip is not None:
      log_clip(i, clip)
    for f in wm_report.write_video(clip, out_dir / "videos" / f"synthesis_{i}", fps=4, scale=2):
      out.append(f"videos/{f.name}")
  return out


def load_fidelity(workdir) -> dict:
  """{"sources": {name: fidelity}}: the filter stage's per-frame fidelity of every frame source against
  the simulator (filter/filter.json) and the DMD-style generator's (policy/dmd_generator/fidelity.json)
  when they exist; {} otherwise."""
  workdir = pathlib.Path(workdir)
  sources = {}
  path = workdir / "filter" / "filter.json"
  if path.exists():
    fid = json.loads(path.read_text()).get("ground_truth", {}).get("fidelity", {})
    sources.update(fid.get("sources") or ({"world_model": fid} if fid else {}))
  from wmdagger_jax.baselines import dmd
  path = workdir / "policy" / dmd.GENERATOR_DIR / dmd.FIDELITY_FILE
  if path.exists():
    sources["dmd"] = json.loads(path.read_text())
  return {"sources": sources} if sources else {}


def build_report(config, workdir, out_dir, log_clip=None) -> dict:
  """The report.json dict of a run directory (videos/figures copied under out_dir); log_clip(i,
  frames) receives each synthesised-vs-true clip."""
  workdir, out_dir = pathlib.Path(workdir), pathlib.Path(out_dir)
  results_path = workdir / "evaluate" / "results.json"
  if not results_path.exists():
    raise FileNotFoundError(f"{results_path} does not exist: run the evaluate stage first")
  results = json.loads(results_path.read_text())
  methods_path = workdir / "policy" / "methods.json"
  train = json.loads(methods_path.read_text()) if methods_path.exists() else {}
  methods = {}
  for m, r in results["methods"].items():
    keep = {k: v for k, v in train.get(m, {}).items() if k in ("demos", "virtual", "expert_labels", "steps",
                                                              "samples", "final_loss", "rounds")}
    methods[m] = wm_report.method_entry(r["success"], train=keep,
                                        mean_length=sum(r["length"]) / max(len(r["length"]), 1))
  stages = {s: _summary(workdir, s) for s in UPSTREAM}
  stages = {s: v for s, v in stages.items() if v}
  stages.pop("policy", None)  # per-method facts are in the method rows
  videos = {"rollouts": {}, "synthesis": [], "figures": []}
  vid_src = workdir / "evaluate" / "videos"
  if vid_src.exists():
    for f in sorted(vid_src.iterdir()):
      if f.suffix in (".mp4", ".gif") and not f.name.startswith("synthesis_"):
        dst = out_dir / "videos" / f.name
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(f, dst)
        method = f.stem.rsplit("_", 1)[0]
        videos["rollouts"].setdefault(method, []).append(f"videos/{f.name}")
  videos["synthesis"] += synthesis_videos(workdir, out_dir, config.eval.num_videos, log_clip=log_clip)
  for stage in ("collect", "world_model", "synthesize", "filter"):
    src = workdir / stage
    if not src.exists():
      continue
    for f in sorted(p for p in src.rglob("*") if p.suffix in FIGURE_SUFFIXES and p.is_file()):
      rel = pathlib.Path("figures") / stage / f.relative_to(src)
      (out_dir / rel).parent.mkdir(parents=True, exist_ok=True)
      shutil.copy2(f, out_dir / rel)
      videos["figures"].append(rel.as_posix())
  return {"task": config.sim.task, "variant": config.variant, "name": config.name,
          "num_episodes": results.get("num_episodes"), "eval_seed": results.get("seed"),
          "methods": methods, "stages": stages, "fidelity": load_fidelity(workdir), "sweeps": load_sweeps(workdir),
          "videos": videos}


def copy_to_workdir(rep: dict, workdir) -> None:
  """docs/design.md: DIR/report.json and DIR/report.md (its links point into DIR/report/)."""
  workdir = pathlib.Path(workdir)
  pipeline.write_json_atomic(workdir / "report.json", rep)
  text = (workdir / "report" / "report.md").read_text() if (workdir / "report" / "report.md").exists() else None
  if text is None:
    return
  for sub in ("plots/", "videos/", "figures/"):
    text = text.replace(f"]({sub}", f"](report/{sub}")
  (workdir / "report.md").write_text(text)


@pipeline.stage("report", sections=("seed", "sim", "data", "policy", "eval"), deps=("evaluate",))
def run(ctx) -> dict:
  # TensorBoard: left the world model's clip, right the simulator's frames for the same actions
  rep = build_report(ctx.config, ctx.workdir, ctx.out_dir,
                     log_clip=lambda i, clip: ctx.log.clip("report", f"synthesised_vs_true_{i}", clip))
  wm_report.write_report(rep, ctx.out_dir)
  if ctx.is_main:
    pipeline.write_json_atomic(ctx.workdir / "report.json", rep)
    text = (ctx.out_dir / "report.md").read_text()
    for sub in ("plots/", "videos/", "figures/"):
      text = text.replace(f"]({sub}", f"](report/{sub}")
    (ctx.workdir / "report.md").write_text(text)
  return {m: {"success_rate": e["success_rate"], "ci95": e["ci95"], "n_episodes": e["n_episodes"]}
          for m, e in rep["methods"].items()}
