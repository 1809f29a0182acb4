"""Metric logging: one JSONL file, TensorBoard event files (tensorboardX, no TensorFlow) and, behind a
flag, Weights & Biases.

Written by process 0 only. Every scalar is checked for NaN/inf when logged, and a non-finite value is
reported in the record (`"nonfinite": [...]`) so that a run's log shows when it went wrong. A run
killed mid-line leaves a torn last line: the next run ends it before appending, and `read_metrics`
skips such a line with a warning.
`clip(stage, tag, frames, step)` puts a video clip in TensorBoard's Images tab as a filmstrip (at most
`max_frames` frames, evenly spaced, side by side): synthesised-vs-true clips and policy rollouts.
Viewing needs `pip install tensorboard` (extra `tensorboard`): `tensorboard --logdir DIR/logs`.

W&B (`wandb=dict(project=..., name=..., mode=...)`, off by default, extra `wandb`) is imported only
when asked for; scalars go to `<stage>/<key>` against a per-stage step metric `<stage>/step`, clips
as wandb.Image filmstrips.
"""

from __future__ import annotations

import json
import logging
import math
import pathlib
import time
from typing import Any, Mapping

import numpy as np


def _to_float(v: Any) -> float:
  try:
    return float(v)
  except (TypeError, ValueError) as e:
    raise TypeError(f"metric value {v!r} is not a scalar") from e


class MetricLogger:
  """Appends `{"stage", "step", "time", **scalars}` lines to `log_dir/metrics.jsonl` and TensorBoard.

  `enabled=False` (processes other than 0) makes every call a no-op. TensorBoard is optional: if
  tensorboardX cannot be imported the JSONL log is still written.
  """

  def __init__(self, log_dir: str | pathlib.Path, enabled: bool = True, tensorboard: bool = True,
               wandb: Mapping[str, Any] | None = None):
    self.enabled = enabled
    self.log_dir = pathlib.Path(log_dir)
    self._tb = None
    self._file = None
    self._wandb = None
    self._wandb_stages: set[str] = set()
    if not enabled:
      return
    if wandb is not None:
      self._wandb = _init_wandb(dict(wandb), self.log_dir)
    self.log_dir.mkdir(parents=True, exist_ok=True)
    path = self.log_dir / "metrics.jsonl"
    torn = path.exists() and path.stat().st_size > 0 and _last_byte(path) != b"\n"
    self._file = open(path, "a", encoding="utf-8")
    if torn:  # a run killed mid-write: keep its torn line on a line of its own
      self._file.write("\n")
    if tensorboard:
      try:
        from tensorboardX import SummaryWriter  # lazy: optional on the GPU image
        self._tb = SummaryWriter(str(self.log_dir / "tensorboard"))
      except ImportError:
        self._tb = None

  def write(self, stage: str, step: int, scalars: Mapping[str, Any]) -> dict:
    """Logs scalars of `stage` at `step`; returns the record written."""
    values = {k: _to_float(v) for k, v in scalars.items()}
    record: dict[str, Any] = {"stage": stage, "step": int(step), "time": round(time.time(), 3), **values}
    bad = sorted(k for k, v in values.items() if not math.isfinite(v))
    if bad:
      record["nonfinite"] = bad
    if not self.enabled:
      return record
    self._file.write(json.dumps(record, allow_nan=True) + "\n")
    self._file.flush()
    if self._tb is not None:
      for k, v in values.items():
        self._tb.add_scalar(f"{stage}/{k}", v, int(step))
    if self._wandb is not None:
      self._wandb_log(stage, step, {f"{stage}/{k}": v for k, v in values.items()})
    return record

  def clip(self, stage: str, tag: str, frames, step: int = 0, max_frames: int = 8) -> np.ndarray:
    """Logs the clip uint8 [T, H, W, 3] as one filmstrip image `<stage>/<tag>` at `step`; returns it."""
    strip = filmstrip(frames, max_frames)
    if not self.enabled:
      return strip
    if self._tb is not None:
      self._tb.add_image(f"{stage}/{tag}", strip, int(step), dataformats="HWC")
    if self._wandb is not None:
      self._wandb_log(stage, step, {f"{stage}/{tag}": self._wandb.Image(strip)})
    return strip

  def _wandb_log(self, stage: str, step: int, data: dict) -> None:
    if stage not in self._wandb_stages:  # each stage counts its own steps
      self._wandb.define_metric(f"{stage}/step")
      self._wandb.define_metric(f"{stage}/*", step_metric=f"{stage}/step")
      self._wandb_stages.add(stage)
    self._wandb.log({**data, f"{stage}/step": int(step)})

  def event(self, stage: str, message: str, **fields: Any) -> None:
    """Logs a non-scalar event (stage started, skipped, finished) to the JSONL file."""
    if not self.enabled:
      return
    record = {"stage": stage, "event": message, "time": round(time.time(), 3), **fields}
    self._file.write(json.dumps(record, default=str) + "\n")
    self._file.flush()

  def flush(self) -> None:
    if self._tb is not None:
      self._tb.flush()

  def close(self) -> None:
    if self._tb is not None:
      self._tb.close()
      self._tb = None
    if self._wandb is not None:
      self._wandb.finish()
      self._wandb = None
    if self._file is not None:
      self._file.close()
      self._file = None


def filmstrip(frames, max_frames: int = 8, gap: int = 2) -> np.ndarray:
  """uint8 [T, H, W, 3] -> uint8 [H, n W + (n - 1) gap, 3]: n = min(T, max_frames) frames, evenly spaced
  from the first to the last, side by side with white gaps."""
  frames = np.asarray(frames)
  if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) == 0:
    raise ValueError(f"a clip must be uint8 [T >= 1, H, W, 3], got {frames.dtype} {list(frames.shape)}")
  idx = np.unique(np.round(np.linspace(0, len(frames) - 1, min(len(frames), max_frames))).astype(int))
  sep = np.full((frames.shape[1], gap, 3), 255, np.uint8)
  parts = [p for i in idx for p in (sep, frames[i])][1:]
  return np.concatenate(parts, axis=1)


def _init_wandb(kw: dict, log_dir: pathlib.Path):
  """wandb.init(**kw) with dir defaulting to log_dir; ImportError naming the extra if wandb is absent."""
  try:
    import wandb
  except ImportError:
    raise ImportError("W&B logging was asked for (run.wandb) but wandb is not installed: "
                      "pip install 'wmdagger_jax[wandb]' (or turn run.wandb off)") from None
  kw.setdefault("dir", str(log_dir))
  wandb.init(**kw)
  return wandb


def _last_byte(path: pathlib.Path) -> bytes:
  with open(path, "rb") as f:
    f.seek(-1, 2)
    return f.read(1)


def read_metrics(log_dir: str | pathlib.Path, stage: str | None = None) -> list[dict]:
  """The records of `log_dir/metrics.jsonl` (of one stage if given), in order; a torn line (a killed
  run's last) is skipped with a warning."""
  path = pathlib.Path(log_dir) / "metrics.jsonl"
  if not path.exists():
    return []
  out = []
  for line in path.read_text(encoding="utf-8").splitlines():
    if line.strip():
      try:
        rec = json.loads(line)
      except ValueError:
        logging.getLogger(__name__).warning("%s: skipping a torn line (a run killed while writing it): %.80s",
                                            path, line)
        continue
      if stage is None or rec.get("stage") == stage:
        out.append(rec)
  return out
