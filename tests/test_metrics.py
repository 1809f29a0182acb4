"""TensorBoard images of clips read back with TensorBoard's own event reader; W&B off by default, optional."""

import subprocess
import sys
import types

import cv2
import numpy as np
import pytest

from wmdagger_jax import metrics


def clip(T=5, H=6, W=4):
  f = np.zeros((T, H, W, 3), np.uint8)
  for t in range(T):
    f[t, :, :, 0] = (20 * t) % 256
    f[t, t % H, :, 1] = 255
  return f


def test_filmstrip_layout():
  frames = clip(T=12)
  strip = metrics.filmstrip(frames, max_frames=4)
  idx = [0, 4, 7, 11]  # evenly spaced, first and last kept
  assert strip.shape == (6, 4 * 4 + 3 * 2, 3)
  for j, t in enumerate(idx):
    np.testing.assert_array_equal(strip[:, j * 6:j * 6 + 4], frames[t])
  assert (strip[:, 4:6] == 255).all()
  with pytest.raises(ValueError, match="uint8"):
    metrics.filmstrip(frames.astype(np.float32))


def test_clips_are_tensorboard_images(tmp_path):
  ea_mod = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator",
                               reason="the tensorboard extra reads the events back")
  log = metrics.MetricLogger(tmp_path / "logs")
  log.write("policy.bc", 3, {"loss": 0.5})
  frames = clip()
  log.clip("report", "synthesised_vs_true_0", frames, step=0)
  log.clip("evaluate", "rollout_bc_1", frames[:2], step=7)
  log.close()
  ea = ea_mod.EventAccumulator(str(tmp_path / "logs" / "tensorboard"), size_guidance={"images": 0})
  ea.Reload()
  assert set(ea.Tags()["images"]) == {"report/synthesised_vs_true_0", "evaluate/rollout_bc_1"}
  img = ea.Images("report/synthesised_vs_true_0")[0]
  png = cv2.imdecode(np.frombuffer(img.encoded_image_string, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
  np.testing.assert_array_equal(png, metrics.filmstrip(frames))
  assert (img.height, img.width) == (6, 5 * 4 + 4 * 2)
  assert ea.Images("evaluate/rollout_bc_1")[0].step == 7
  assert ea.Scalars("policy.bc/loss")[0].value == 0.5


def test_wandb_is_off_by_default_and_never_required(tmp_path, monkeypatch):
  # off by default: a run's logger never imports wandb
  code = ("import sys; from wmdagger_jax import metrics, config; "
          "assert config.base_config().run.wandb is False; "
          f"l = metrics.MetricLogger({str(tmp_path / 'a')!r}); l.write('s', 0, {{'x': 1}}); l.close(); "
          "assert 'wandb' not in sys.modules, 'wandb imported'")
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
  assert out.returncode == 0, out.stderr[-2000:]
  # asked for but missing: one clear error naming the extra
  monkeypatch.setitem(sys.modules, "wandb", None)
  with pytest.raises(ImportError, match=r"pip install 'wmdagger_jax\[wandb\]'"):
    metrics.MetricLogger(tmp_path / "b", wandb={"project": "p"})


def test_wandb_calls(tmp_path, monkeypatch):
  """What the logger hands wandb (a recording stand-in module): init with the log dir, per-stage step metrics."""
  calls = []
  fake = types.SimpleNamespace(
      init=lambda **kw: calls.append(("init", kw)), log=lambda d: calls.append(("log", d)),
      define_metric=lambda name, **kw: calls.append(("define", name, kw)), finish=lambda: calls.append(("finish",)),
      Image=lambda a: ("Image", a.shape))
  monkeypatch.setitem(sys.modules, "wandb", fake)
  log = metrics.MetricLogger(tmp_path / "logs", wandb={"project": "p", "mode": "offline"})
  log.write("world_model", 10, {"loss": 2.0})
  log.write("world_model", 20, {"loss": 1.0})
  log.clip("report", "c0", clip())
  log.close()
  assert calls[0] == ("init", {"project": "p", "mode": "offline", "dir": str(tmp_path / "logs")})
  assert ("define", "world_model/*", {"step_metric": "world_model/step"}) in calls
  logs = [c[1] for c in calls if c[0] == "log"]
  assert logs[:2] == [{"world_model/loss": 2.0, "world_model/step": 10}, {"world_model/loss": 1.0, "world_model/step": 20}]
  assert logs[2] == {"report/c0": ("Image", (6, 28, 3)), "report/step": 0}
  assert calls[-1] == ("finish",)


def test_wandb_offline_run(tmp_path, monkeypatch):
  wandb = pytest.importorskip("wandb", reason="W&B is optional (extra 'wandb')")
  monkeypatch.setenv("WANDB_SILENT", "true")
  log = metrics.MetricLogger(tmp_path / "logs", wandb={"project": "wmdagger_test", "mode": "offline"})
  log.write("policy.bc", 1, {"loss": 0.25})
  log.clip("evaluate", "rollout_bc_0", clip())
  log.close()
  runs = list((tmp_path / "logs" / "wandb").glob("offline-run-*"))
  assert len(runs) == 1 and list(runs[0].glob("*.wandb")), list((tmp_path / "logs").rglob("*"))[:20]
  assert wandb.run is None
