"""Report rendering from a synthetic report.json; sweep plots; videos read back with OpenCV/Pillow."""

import json
import re

import numpy as np
import pytest

from wmdagger_jax import report, stats, video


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


def test_comparison_bar_chart_holds_rates_and_wilson_intervals():
  methods = synthetic_report()["methods"]
  fig = report.comparison_figure(methods)
  ax = fig.axes[0]
  order = ["bc", "wm_dagger", "dagger_oracle", "wm_dagger_no_filter"]  # MAIN_ORDER first, then the rest
  assert [p.get_height() for p in ax.patches] == pytest.approx([100 * methods[m]["success_rate"] for m in order])
  # error bars: one vertical segment per bar from the Wilson lower to upper bound, computed independently
  segs = ax.collections[0].get_segments()
  for m, seg in zip(order, segs):
    k = methods[m]["successes"]
    lo, hi = stats.wilson_interval(k, 30)
    assert sorted(seg[:, 1]) == pytest.approx([100 * lo, 100 * hi])
  labels = [t.get_text() for t in ax.get_xticklabels()]
  assert labels[1] == "WM-DAgger (ours)\n(n=30)"


def test_validate_report_names_the_field():
  rep = synthetic_report()
  del rep["methods"]["bc"]["ci95"]
  with pytest.raises(ValueError, match="methods.bc lacks 'ci95'"):
    report.validate_report(rep)
  rep = synthetic_report()
  rep["methods"]["bc"]["success_rate"] = 0.99
  with pytest.raises(ValueError, match="methods.bc"):
    report.validate_report(rep)


def test_videos_round_trip(tmp_path):
  import cv2
  from PIL import Image
  T = 6
  frames = np.zeros((T, 32, 48, 3), np.uint8)
  for t in range(T):
    frames[t, :, :, 0] = 40 * t  # red ramps up over time
    frames[t, 8:24, 8:24, 1] = 200
  both = report.side_by_side(frames, frames[:, :, ::-1])
  assert both.shape == (T, 32, 98, 3) and (both[:, :, 48:50] == 255).all()
  mp4, gif = report.write_video(frames, tmp_path / "clip", fps=5)
  assert video.mp4_codec(mp4) == "avc1"  # H.264 (browsers play it), not MPEG-4 Part 2 ('mp4v')
  cap = cv2.VideoCapture(str(mp4))
  got = []
  while True:
    ok, f = cap.read()
    if not ok:
      break
    got.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
  assert len(got) == T
  # lossy codec: compare the mean red level per frame
  assert np.allclose([g[..., 0].mean() for g in got], [40 * t for t in range(T)], atol=6)
  im = Image.open(gif)
  assert im.n_frames == T
  with pytest.raises(ValueError, match="uint8"):
    report.write_video(frames.astype(np.float32), tmp_path / "bad")
