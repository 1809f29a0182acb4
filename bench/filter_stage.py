"""The filter stage (`virtual.run_filter`) on a run directory's synthesis tiled to N clips: where its
time goes. Copies the plan and the shards (frames and true frames repeated) into OUT/synthesize, runs the
stage into OUT/filter with the run's demos and world model, and prints the device, the wall time, the
stage's parts (`*_seconds`) and the ground truth's (`ground_truth.seconds`, with `sources_parts`).
  python bench/filter_stage.py RUN_DIR N OUT [--config configs/push.py:tiny] [--config.KEY=VALUE ...]
(the run's config and overrides, as train.py takes them); e.g. a tiny run's directory at 3000 clips: the
gpu config's 24,000 frames at 2k = 8.
"""
import argparse
import json
import pathlib
import shutil
import time

import jax
import numpy as np

from wmdagger_jax import cli
from wmdagger_jax.aggregation import rollout, synthesis, virtual
from wmdagger_jax.aggregation.corrective import Plan
from wmdagger_jax.rundir import RunDir


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("run_dir")
  ap.add_argument("n", type=int)
  ap.add_argument("out")
  ap.add_argument("--config", default="configs/push.py:tiny", help="the run's config (as train.py takes it)")
  a, overrides = ap.parse_known_args()
  config = cli.parse_run_args(["--config", a.config, *overrides]).config
  run, out = RunDir(a.run_dir), pathlib.Path(a.out)
  plan = Plan.load(pathlib.Path(a.run_dir) / "synthesize" / synthesis.PLAN_FILE)
  shards = synthesis.read_shards(pathlib.Path(a.run_dir) / "synthesize", len(plan), config.synthesis.shard_size)
  rows = np.resize(np.arange(len(plan)), a.n)
  if out.exists():
    shutil.rmtree(out)
  synth = out / "synthesize"
  (synth / synthesis.SHARDS_DIR).mkdir(parents=True)
  plan.take(rows).save(synth / synthesis.PLAN_FILE)
  size = config.synthesis.shard_size
  for i in range(0, a.n, size):
    r = rows[i:i + size]
    rollout.write_shard(rollout.shard_path(synth / synthesis.SHARDS_DIR, i // size), rows=np.arange(i, i + len(r)),
                        frames=shards["frames"][r], true_frames=shards["true_frames"][r])
  (out / "filter").mkdir()
  demos, wm = run.expert_demos(), run.world_model()[:2]
  dev = jax.devices()[0]
  print(f"device: {dev.platform} {dev.device_kind}; clips {a.n}, frames {shards['frames'].shape[1:]} a clip")
  t = time.perf_counter()
  summary = virtual.run_filter(config, demos, synth, out / "filter", lambda: wm)
  print(f"filter stage: {time.perf_counter() - t:.1f} s wall")
  print(json.dumps({k: v for k, v in summary.items() if k.endswith("_seconds")}))
  report = json.loads((out / "filter" / virtual.REPORT_FILE).read_text())
  print(json.dumps(report.get("ground_truth", {}).get("seconds", {})))


if __name__ == "__main__":
  main()
