"""The report's figures (plots.py): the main comparison's bar chart holds the rates and their Wilson
intervals, in the registry's row order with its labels."""

import pytest
from report_cases import synthetic_report

from wmdagger_jax import methods as registry
from wmdagger_jax import plots, stats


def test_comparison_bar_chart_holds_rates_and_wilson_intervals():
  methods = synthetic_report()["methods"]
  fig = plots.comparison_figure(methods, registry.in_table("main"), registry.label)
  ax = fig.axes[0]
  order = ["bc", "wm_dagger", "dagger_oracle", "wm_dagger_no_filter"]  # the main table's rows first, then the rest
  assert [p.get_height() for p in ax.patches] == pytest.approx([100 * methods[m]["success_rate"] for m in order])
  # error bars: one vertical segment per bar from the Wilson lower to upper bound, computed independently
  segs = ax.collections[0].get_segments()
  for m, seg in zip(order, segs):
    k = methods[m]["successes"]
    lo, hi = stats.wilson_interval(k, 30)
    assert sorted(seg[:, 1]) == pytest.approx([100 * lo, 100 * hi])
  labels = [t.get_text() for t in ax.get_xticklabels()]
  assert labels[1] == "WM-DAgger (ours)\n(n=30)"
