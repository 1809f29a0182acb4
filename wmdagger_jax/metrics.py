"""Metric logging: one JSONL file and TensorBoard event files (tensorboardX, no TensorFlow).

Written by process 0 only. Every scalar is checked for NaN/inf when logged, and a non-finite value is
reported in the record (`"nonfinite": [...]`) so that a run's log shows when it went wrong. A run
killed mid-line leaves a torn last line: the next run ends it before appending, and `read_metrics`
skips such a line with a warning.
"""

from __future__ import annotations

import json
import logging
import math
import pathlib
import time
from typing import Any, Mapping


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

  def __init__(self, log_dir: str | pathlib.Path, enabled: bool = True, tensorboard: bool = True):
    self.enabled = enabled
    self.log_dir = pathlib.Path(log_dir)
    self._tb = None
    self._file = None
    if not enabled:
      return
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
    return record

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
    if self._file is not None:
      self._file.close()
      self._file = None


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
