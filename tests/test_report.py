"""Report rendering (report.py) from a synthetic report.json: the tables, the sweep plot, the links."""

import json

import pytest

from report_cases import synthetic_report

from wmdagger_jax import report, stats


def test_render_from_synthetic_report_json(tmp_path):
  rep = synthetic_report()
  (tmp_path / "in.json").write_text(json.dumps(rep))
  rep = json.loads((tmp_path / "in.json").read_text())
  js, md = report.write_report(rep, tmp_path)
  text = md.read_text()
  back = json.loads(js.read_text())
  assert back["methods"]["wm_dagger"]["n_episodes"] == 30
  # the main table row of WM-DAgger: 28/30 = 93.3 %, Wilson interval computed independently
  lo, hi = stats.wilson_interval(28, 30)
  row = next(l for l in text.splitlines() if l.startswith("| WM-DAgger (ours)"))
  assert f"| 93.3 | [{100 * lo:.1f}, {100 * hi:.1f}] | 30 |" in row and "virtual 640" in row
  assert "| Standard BC | 26.7 |" in text
  assert "expert_labels 1200" in text
  # ablation table holds full + w/o filter, in the paper's order
  abl = text[text.index("**Ablations**"):]
  assert abl.index("WM-DAgger") < abl.index("w/o Filter")
  # sweep table: one column per shot count, rows per method
  header = next(l for l in text.splitlines() if l.startswith("| Method | 1-shot"))
  assert header.count("-shot") == 5
  plot = tmp_path / "plots" / "success_vs_demos.png"
  assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and plot.stat().st_size > 5000
  assert "![success vs demos](plots/success_vs_demos.png)" in text
  assert "| psnr | 27.51 |" in text and "| encoder | tokenizer |" in text
  assert "[bc_0.mp4](videos/bc_0.mp4)" in text
  bars = tmp_path / "plots" / "success_rates.png"  # the main comparison, in every report
  assert bars.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
  assert "![success rates with 95% intervals](plots/success_rates.png)" in text


def test_validate_report_names_the_field():
  rep = synthetic_report()
  del rep["methods"]["bc"]["ci95"]
  with pytest.raises(ValueError, match="methods.bc lacks 'ci95'"):
    report.validate_report(rep)
  rep = synthetic_report()
  rep["methods"]["bc"]["success_rate"] = 0.99
  with pytest.raises(ValueError, match="methods.bc"):
    report.validate_report(rep)
