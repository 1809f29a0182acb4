"""Report rendering (report.py) from a synthetic report.json: the tables, the sweep plot, the links."""

import json

import numpy as np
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


def _row(text, start):
  return next(l for l in text.splitlines() if l.startswith(start))


def test_paper_numbers_beside_ours(tmp_path):
  """A 5-shot push report: the main table's "Paper (%)" column holds the paper's 5-shot numbers (blank for
  a method it did not report), the ablations (reported at 20 demos only) have none; the demos sweep
  gets a paper row under each method over the union of both shot counts; the plot draws them."""
  rep = synthetic_report()
  rep["num_demos"] = 5
  rep["sweeps"]["demos"] = {m: [p for p in pts if p["x"] in (1, 3, 5)] for m, pts in rep["sweeps"]["demos"].items()}
  _, md = report.write_report(rep, tmp_path / "a")
  text = md.read_text()
  assert _row(text, "| Method | Success (%)").endswith("| Paper (%) |")
  assert _row(text, "| Standard BC |").endswith("| 26.7 |") and _row(text, "| WM-DAgger (ours) |").endswith("| 93.3 |")
  assert _row(text, "| DAgger (oracle expert) |").endswith("| |")
  lines = text.splitlines()
  note = next(i for i, l in enumerate(lines) if "the WM-DAgger paper reports on its real robot (push, 5 demos;" in l)
  assert lines[note - 1] == "" and lines[note - 2].startswith("| ")  # a blank line ends the table before it
  abl = text[text.index("**Ablations**"):text.index("**Success (%) vs")]
  assert "Paper" not in abl
  sweep = text[text.index("**Success (%) vs"):]
  assert _row(sweep, "| Method |") == "| Method | 1-shot | 3-shot | 5-shot | 10-shot | 20-shot |"
  assert _row(sweep, "| Standard BC, paper |") == "| Standard BC, paper | 6.7 | 20.0 | 26.7 | 30.0 | 30.0 |"
  ours = _row(sweep, "| Standard BC |").split("|")[2:-1]
  assert all(c.strip() for c in ours[:3]) and not any(c.strip() for c in ours[3:])  # 10, 20: not run
  assert "DMD" not in sweep  # no paper row for a method the sweep did not run
  rep["num_demos"] = 20
  _, md = report.write_report(rep, tmp_path / "b")
  abl = md.read_text()[md.read_text().index("**Ablations**"):]
  assert _row(abl, "| w/o Filter |").endswith("| 66.7 |") and _row(abl, "| WM-DAgger (ours) |").endswith("| 96.7 |")


def test_sweep_plot_draws_the_paper_curves(tmp_path):
  import cv2
  from wmdagger_jax import paper, plots
  sweep = synthetic_report()["sweeps"]["demos"]
  plain = plots.plot_sweep("demos", sweep, tmp_path / "plain.png", xlabel="demos")
  ref = plots.plot_sweep("demos", sweep, tmp_path / "ref.png", xlabel="demos", paper=paper.PUSH_DEMOS)
  a, b = cv2.imread(str(plain)), cv2.imread(str(ref))
  assert a.shape == b.shape and (a != b).any(axis=-1).mean() > 0.01  # two more curves and legend rows


def test_paired_section_against_bc_on_the_same_episodes(tmp_path):
  """report.json's "paired" from evaluate/results.json's per-episode flags: each method against BC,
  the 2 x 2 counts by numpy, the p-value by scipy's exact binomial test of the discordant split, and
  the row in report.md; no section without BC, none for a method on other episodes."""
  scipy_stats = pytest.importorskip("scipy.stats")
  rng = np.random.default_rng(1)
  flags = {"bc": rng.random(64) < 0.4, "wm_dagger": rng.random(64) < 0.7, "oracle_wm": rng.random(64) < 0.8}
  results = {"methods": {m: {"success": f.tolist(), "length": [10] * 64} for m, f in flags.items()}}
  results["methods"]["dmd"] = {"success": [True] * 10, "length": [5] * 10}  # other episodes: left out
  paired = report.paired_section(results)
  assert paired["reference"] == "bc" and sorted(paired["methods"]) == ["oracle_wm", "wm_dagger"]
  for m in ("wm_dagger", "oracle_wm"):
    a, b, c = flags[m], flags["bc"], paired["methods"][m]
    assert (c["a_only"], c["b_only"], c["both"], c["neither"]) == (
        int(np.sum(a & ~b)), int(np.sum(~a & b)), int(np.sum(a & b)), int(np.sum(~a & ~b)))
    want = scipy_stats.binomtest(c["a_only"], c["a_only"] + c["b_only"], 0.5).pvalue
    assert c["p_value"] == pytest.approx(want, rel=1e-12)
  assert report.paired_section({"methods": {"wm_dagger": results["methods"]["wm_dagger"]}}) == {}
  rep = synthetic_report()
  rep["paired"] = paired
  text = report.write_report(rep, tmp_path)[1].read_text()
  c = paired["methods"]["wm_dagger"]
  row = next(l for l in text.splitlines() if l.startswith("| WM-DAgger (ours) | ") and "points" in l)
  assert row == (f"| WM-DAgger (ours) | {c['a_only']} | {c['b_only']} | {c['both']} | {c['neither']} | "
                 f"{100 * c['difference']:+.1f} points | {c['p_value']:.2g} |")
  assert "## Paired with Standard BC (the same initial states)" in text
