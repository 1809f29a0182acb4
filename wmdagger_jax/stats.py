"""Statistics of success rates: Wilson score intervals (Wilson 1927), their aggregation, paired tests.

Pure numpy/python; no scipy needed at run time (tests compare against scipy.stats.binomtest). Paired
comparisons of two methods on the same episodes: `paired_comparison` (exact McNemar).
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


def binomial_two_sided_half(k: int, n: int) -> float:
  """Exact two-sided p-value of k successes in n trials under p = 1/2: min(1, 2 P(X <= min(k, n - k)))
  for X ~ Binomial(n, 1/2) (the distribution is symmetric, so this is also scipy's "two-sided" rule);
  n = 0 gives 1."""
  k, n = int(k), int(n)
  if n < 0 or k < 0 or k > n:
    raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
  if n == 0:
    return 1.0
  tail = sum(math.comb(n, i) for i in range(min(k, n - k) + 1)) / 2.0 ** n
  return min(1.0, 2.0 * tail)


def paired_comparison(a, b) -> dict:
  """Two methods evaluated on the same episodes (the same initial states, in order): the counts of the
  2 x 2 table, the difference of their success rates and the exact McNemar p-value (the discordant
  episodes' split under "neither is better": `binomial_two_sided_half`). Paired, it sees differences
  that two overlapping Wilson intervals cannot: the episodes both solve or both fail carry no
  information about which method is better. a, b: sequences of booleans of one length."""
  a, b = [bool(x) for x in a], [bool(x) for x in b]
  if len(a) != len(b):
    raise ValueError(f"paired comparison needs the same episodes for both methods, got {len(a)} and {len(b)} "
                     "flags")
  n = len(a)
  a_only = sum(x and not y for x, y in zip(a, b))
  b_only = sum(y and not x for x, y in zip(a, b))
  both = sum(x and y for x, y in zip(a, b))
  return {"n_episodes": n, "both": both, "a_only": a_only, "b_only": b_only, "neither": n - both - a_only - b_only,
          "difference": (a_only - b_only) / n if n else float("nan"),
          "p_value": binomial_two_sided_half(a_only, a_only + b_only)}
