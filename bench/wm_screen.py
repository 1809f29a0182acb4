"""Screens world-model variants at equal budget: one pipeline run per variant, sharing every stage the
variant does not change (collect, tokenizer, ...), then one table of what each variant's world model does.

  python bench/wm_screen.py --config configs/push.py:tiny --workdir /tmp/screen \
      --variant paper: --variant raw_anchor:world_model.ray_shift=raw,world_model.condition_frame=anchor \
      --set world_model.steps=1000 --stages world_model,synthesize,filter --out /tmp/screen/screen.json

A variant is `name:key=value,key=value` (dotted config keys; values parsed as Python literals when they
parse, else strings); `--set` overrides apply to every variant. Each variant runs in
WORKDIR/<name>/ up to the last of `--stages` (the stages it needs before them are run or linked from an
earlier variant with the same fingerprint, `rundir.link_matching_stages`), so a variant is resumable and
a rerun recomputes nothing. Figures per variant (JSON, one object per variant, rewritten after each):
  world_model: held-out PSNR with the true poses, zero motion and shuffled poses (and their gaps),
               copy-last and the tokenizer ceiling, the flow loss at fixed lambda with true vs zero motion;
  filter:      PSNR of the synthesised clips against the simulator per source (world model, copy of
               I_m, tokenizer round trip), over the recovery frames and at frames 1 and 2k.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import pathlib
import re
import sys
import time

from wmdagger_jax import config as wm_config
from wmdagger_jax import configs as wm_configs
from wmdagger_jax import parallel, pipeline, rundir, sweep


def parse_assignments(text: str) -> dict:
  """'a.b=1,c.d=x,y' -> {"a.b": 1, "c.d": "x,y"}: a comma starts a new assignment only before `key=`."""
  out = {}
  for item in filter(None, (s.strip() for s in re.split(r",(?=\s*[A-Za-z_][\w.]*=)", text))):
    key, sep, value = item.partition("=")
    if not sep:
      raise SystemExit(f"bad assignment {item!r}: expected key=value")
    try:
      out[key] = ast.literal_eval(value)
    except (ValueError, SyntaxError):
      out[key] = value
  return out


def variant_row(name: str, vdir: pathlib.Path, overrides: dict, seconds: float) -> dict:
  row = {"variant": name, "overrides": overrides, "seconds": round(seconds, 1)}
  for stage in ("tokenizer", "world_model", "synthesize", "filter"):
    st = pipeline.stage_status(vdir, stage)
    if st is not None:
      row[f"{stage}_seconds"] = round(st.get("seconds", 0.0), 1)
  wm = (pipeline.stage_status(vdir, "world_model") or {}).get("summary", {})
  if wm:
    row["world_model"] = {k: wm[k] for k in wm if k.startswith(("psnr", "ssim", "flow_loss"))}
    row["world_model"]["gap_true_minus_zero_db"] = round(wm["psnr_true"] - wm["psnr_zero"], 3)
  tok = (pipeline.stage_status(vdir, "tokenizer") or {}).get("summary", {})
  if tok:
    row["tokenizer_psnr_db"] = tok.get("recon_psnr_db")
  fj = vdir / "filter" / "filter.json"
  if fj.exists():
    fid = json.loads(fj.read_text()).get("ground_truth", {}).get("fidelity", {})
    row["fidelity"] = {src: {"recovery_psnr": round(f["recovery_psnr_mean"], 3),
                             "frame_1": f["psnr_per_frame"][0], "frame_2k": f["psnr_per_frame"][-1],
                             "recovery_ssim": round(f["recovery_ssim_mean"], 4)}
                       for src, f in (fid.get("sources") or {}).items()}
  return row


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--config", required=True, help="config file[:variant], e.g. configs/push.py:gpu")
  ap.add_argument("--workdir", required=True)
  ap.add_argument("--variant", action="append", required=True, help="name:key=value,...")
  ap.add_argument("--set", action="append", default=[], help="key=value,... applied to every variant")
  ap.add_argument("--stages", default="world_model,synthesize,filter",
                  help="the stages to reach (their upstream stages run or are linked)")
  ap.add_argument("--reuse", action="append", default=[], help="run directories whose matching stages are linked")
  ap.add_argument("--out", default=None, help="JSON file of the table (default WORKDIR/screen.json)")
  a = ap.parse_args(argv)
  parallel.configure_xla()  # this entry point's one side effect, before JAX starts
  base = wm_configs.load(a.config)
  common = {}
  for s in a.set:
    common.update(parse_assignments(s))
  last = max(wm_config.STAGES.index(s.strip()) for s in a.stages.split(","))
  stages = ",".join(wm_config.STAGES[:last + 1])
  workdir = pathlib.Path(a.workdir)
  out = pathlib.Path(a.out or workdir / "screen.json")
  rows, sources = [], [pathlib.Path(r) for r in a.reuse]
  for spec in a.variant:
    name, _, text = spec.partition(":")
    overrides = {**common, **parse_assignments(text), "run.stages": stages}
    cfg = sweep.with_overrides(base, overrides)
    vdir = workdir / name
    linked = rundir.link_matching_stages(cfg, sources, vdir)
    print(f"[screen {name}] overrides {overrides}; linked: {', '.join(linked) or 'none'}", flush=True)
    t0 = time.time()
    pipeline.run(cfg, vdir, echo=lambda m, n=name: print(f"[{n}] {m}", flush=True))
    rows.append(variant_row(name, vdir, overrides, time.time() - t0))
    sources.append(vdir)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=1))
    if os.environ.get("OUT"):  # the device tool's return folder: results come back even if a later variant is cut
      (pathlib.Path(os.environ["OUT"]) / out.name).write_text(json.dumps(rows, indent=1))
    print(json.dumps(rows[-1]), flush=True)
  return 0


if __name__ == "__main__":
  sys.exit(main())
