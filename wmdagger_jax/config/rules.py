"""The validation rules of config values: each `rule(value) -> (ok, what was expected)`, the
expectation phrased for the one-line error (`--config.KEY=VALUE is invalid: expected ...`)."""

from __future__ import annotations

import difflib
import math
import re


def positive_int(v):
  return isinstance(v, int) and not isinstance(v, bool) and v > 0, "a positive integer"


def nonneg_int(v):
  return isinstance(v, int) and not isinstance(v, bool) and v >= 0, "a non-negative integer"


def positive(v):
  return isinstance(v, (int, float)) and math.isfinite(v) and v > 0, "a positive finite number"


def nonneg(v):
  return isinstance(v, (int, float)) and math.isfinite(v) and v >= 0, "a non-negative finite number"


def in_range(lo, hi):
  def check(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and lo <= v <= hi, f"a number in [{lo}, {hi}]"
  return check


def finite(v):
  return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v), "a finite number"


def boolean(v):
  return isinstance(v, bool), "true or false"


def text(v):
  return isinstance(v, str), "a string"


def ema_decay(v):
  ok = isinstance(v, (int, float)) and not isinstance(v, bool) and 0.0 <= v < 1.0
  return ok, "a number in [0.0, 1.0) (at 1.0 the EMA weights used downstream stay the initialisation)"


def run_name(v):
  ok = isinstance(v, str) and re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", v) is not None and ".." not in v
  return ok, "a plain name of letters, digits, '_', '-' and '.' (no '/' or '..': it names runs/<name>_<variant>)"


def one_of(*options):
  def check(v):
    expected = "one of " + ", ".join(repr(o) for o in options)
    if v not in options and isinstance(v, str):
      close = difflib.get_close_matches(v, [o for o in options if isinstance(o, str)], n=1)
      expected += f" (did you mean {close[0]!r}?)" if close else ""
    return v in options, expected
  return check


def image_size(v):
  ok = (isinstance(v, (tuple, list)) and len(v) == 2
        and all(isinstance(x, int) and x >= 16 and x % 8 == 0 for x in v))
  return ok, "a pair (H, W) of integers >= 16, each a multiple of 8"


def int_tuple(v):
  ok = isinstance(v, (tuple, list)) and len(v) > 0 and all(isinstance(x, int) and x > 0 for x in v)
  return ok, "a non-empty tuple of positive integers"


def csv_of(options):
  """A comma-separated list of `options` (a tuple, or a callable giving it when checked)."""
  def check(v):
    opts = options() if callable(options) else options
    items = [s.strip() for s in str(v).split(",") if s.strip()]
    return bool(items) and all(s in opts for s in items), "a comma-separated list of " + ", ".join(opts)
  return check


def all_or_csv_of(options):
  def check(v):
    return v == "all" or csv_of(options)(v)[0], "'all' or a comma-separated list of " + ", ".join(options)
  return check


def empty_or_csv_of(options):
  def check(v):
    return v == "" or csv_of(options)(v)[0], "'' or a comma-separated list of " + ", ".join(options)
  return check


def parse_workspace(v):
  """synthesis.workspace -> "sim", None, or (lo [3], hi [3]) metres; ValueError naming the problem."""
  if v == "sim":
    return "sim"
  if v == "none":
    return None
  try:
    x = [float(s) for s in str(v).split(",")]
  except ValueError:
    x = []
  if len(x) != 6 or not all(math.isfinite(a) for a in x) or not all(x[i] < x[i + 3] for i in range(3)):
    raise ValueError(f"synthesis.workspace={v!r}: expected 'sim', 'none' or 'x0,y0,z0,x1,y1,z1' (metres) "
                     f"with x0 < x1, y0 < y1, z0 < z1")
  return (tuple(x[:3]), tuple(x[3:]))


def workspace(v):
  try:
    parse_workspace(v)
    return True, ""
  except ValueError:
    return False, "'sim', 'none' or six comma-separated numbers x0,y0,z0,x1,y1,z1 with x0 < x1, y0 < y1, z0 < z1"
