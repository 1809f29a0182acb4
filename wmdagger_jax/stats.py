"""Statistics of success rates: Wilson score intervals (Wilson 1927) and their aggregation.

Pure numpy/python; no scipy needed at run time (tests compare against scipy.stats.binomtest).
"""

from __future__ import annotations

import math
from statistics import NormalDist


def _z(confidence: float) -> float:
  """Two-sided standard-normal quantile z_{1 - (1 - confidence) / 2}."""
  if not 0.0 < confidence < 1.0:
    raise ValueError(f"confidence must be in (0, 1), got {confidence}")
  if abs(confidence - 0.95) < 1e-12:
    return 1.959963984540054
  return NormalDist().inv_cdf(1.0 - (1.0 - confidence) / 2.0)


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
  """Wilson score interval (lo, hi) for a binomial proportion successes / n.

  centre = (p + z^2 / 2n) / (1 + z^2 / n), half = z / (1 + z^2 / n) * sqrt(p (1 - p) / n + z^2 / 4n^2).
  n = 0 gives (0, 1) (no information). Raises ValueError for successes outside [0, n].
  """
  successes, n = int(successes), int(n)
  if n < 0 or successes < 0 or successes > n:
    raise ValueError(f"need 0 <= successes <= n, got successes={successes}, n={n}")
  if n == 0:
    return 0.0, 1.0
  z = _z(confidence)
  p = successes / n
  denom = 1.0 + z * z / n
  centre = (p + z * z / (2 * n)) / denom
  half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
  lo, hi = max(0.0, centre - half), min(1.0, centre + half)
  if successes == 0:
    lo = 0.0
  if successes == n:
    hi = 1.0
  return lo, hi


def success_summary(successes, confidence: float = 0.95) -> dict:
  """{"success_rate", "ci95": [lo, hi], "successes", "n_episodes"} of a sequence of booleans."""
  flags = [bool(s) for s in successes]
  k, n = sum(flags), len(flags)
  lo, hi = wilson_interval(k, n, confidence)
  return {"success_rate": (k / n) if n else float("nan"), "ci95": [lo, hi], "successes": k, "n_episodes": n}
