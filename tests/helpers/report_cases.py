"""A synthetic report.json dict (tests/test_report.py, tests/test_plots.py)."""

import numpy as np

from wmdagger_jax import report, stats


def synthetic_report():
  r = np.random.default_rng(0)
  methods = {
      "bc": report.method_entry([True] * 8 + [False] * 22, train={"demos": 5, "virtual": 0}),
      "wm_dagger": report.method_entry([True] * 28 + [False] * 2, train={"demos": 5, "virtual": 640}),
      "wm_dagger_no_filter": report.method_entry([True] * 14 + [False] * 16),
      "dagger_oracle": report.method_entry([True] * 30, train={"demos": 5, "expert_labels": 1200}),
  }
  sweep = {m: [dict(x=k, **stats.success_summary(r.random(30) < p)) for k in (1, 3, 5, 10, 20)]
           for m, p in (("bc", 0.3), ("wm_dagger", 0.9))}
  return {"task": "push", "variant": "tiny", "num_episodes": 30, "methods": methods,
          "stages": {"world_model": {"psnr": 27.51234, "ssim": 0.81}, "filter": {"kept": 64, "total": 128,
                                                                                 "encoder": "tokenizer"}},
          "sweeps": {"demos": sweep}, "videos": {"rollouts": {"bc": ["videos/bc_0.mp4"]}}}
