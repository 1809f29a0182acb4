"""Wilson interval vs an independent closed form (quadratic root solve) and vs scipy."""

import itertools
import math

import numpy as np
import pytest

from wmdagger_jax import stats


def _wilson_by_roots(k, n, z=1.959963984540054):
  # The Wilson interval is the set of p0 with |p_hat - p0| <= z sqrt(p0 (1 - p0) / n): the roots of
  # (1 + z^2/n) p0^2 - (2 p_hat + z^2/n) p0 + p_hat^2 = 0.
  ph = k / n
  a, b, c = 1 + z * z / n, -(2 * ph + z * z / n), ph * ph
  r = np.roots([a, b, c]).real
  return float(r.min()), float(r.max())


@pytest.mark.parametrize("k,n", [(0, 10), (1, 10), (5, 10), (9, 10), (10, 10), (28, 30), (64, 256), (1, 1)])
def test_wilson_matches_quadratic_roots(k, n):
  lo, hi = stats.wilson_interval(k, n)
  rlo, rhi = _wilson_by_roots(k, n)
  assert lo == pytest.approx(max(rlo, 0.0), abs=1e-9)
  assert hi == pytest.approx(min(rhi, 1.0), abs=1e-9)


@pytest.mark.parametrize("k,n", [(0, 30), (8, 30), (22, 30), (30, 30), (100, 256), (3, 7)])
@pytest.mark.parametrize("conf", [0.9, 0.95, 0.99])
def test_wilson_matches_scipy(k, n, conf):
  scipy_stats = pytest.importorskip("scipy.stats")
  ci = scipy_stats.binomtest(k, n).proportion_ci(confidence_level=conf, method="wilson")
  lo, hi = stats.wilson_interval(k, n, conf)
  assert lo == pytest.approx(ci.low, abs=1e-9)
  assert hi == pytest.approx(ci.high, abs=1e-9)


def test_wilson_contains_p_hat_and_shrinks_with_n():
  prev = 1.0
  for n in (10, 40, 160, 640):
    lo, hi = stats.wilson_interval(n // 4, n)
    assert lo < 0.25 < hi
    assert hi - lo < prev
    prev = hi - lo
  assert math.isclose(prev, 2 * 1.96 * math.sqrt(0.25 * 0.75 / 640), rel_tol=0.02)  # ~ Wald for large n


def test_errors_and_summary():
  with pytest.raises(ValueError, match="successes"):
    stats.wilson_interval(5, 4)
  with pytest.raises(ValueError, match="confidence"):
    stats.wilson_interval(1, 4, confidence=1.5)
  assert stats.wilson_interval(0, 0) == (0.0, 1.0)
  s = stats.success_summary([True, False, True, True])
  assert s["successes"] == 3 and s["n_episodes"] == 4 and s["success_rate"] == 0.75
  assert s["ci95"] == list(stats.wilson_interval(3, 4))


@pytest.mark.parametrize("k,n", [(0, 0), (0, 1), (3, 10), (7, 10), (5, 10), (12, 51), (40, 51), (0, 30)])
def test_two_sided_binomial_matches_scipy(k, n):
  """The exact McNemar p-value's binomial tail against scipy.stats.binomtest(k, n, 0.5) (two-sided)."""
  scipy_stats = pytest.importorskip("scipy.stats")
  want = 1.0 if n == 0 else scipy_stats.binomtest(k, n, 0.5).pvalue
  assert stats.binomial_two_sided_half(k, n) == pytest.approx(want, rel=1e-12, abs=1e-15)


def test_paired_comparison_counts_and_mcnemar_by_brute_force():
  """The 2 x 2 table counted by brute force over random paired flags, and the p-value equal to the
  fraction of the 2^d sign assignments of the d discordant episodes at least as lopsided (the exact
  McNemar test written out: each discordant episode is a fair coin under the null)."""
  rng = np.random.default_rng(0)
  for n in (1, 7, 16):
    a, b = rng.random(n) < 0.6, rng.random(n) < 0.4
    r = stats.paired_comparison(a.tolist(), b.tolist())
    assert (r["both"], r["a_only"], r["b_only"], r["neither"]) == (
        int(np.sum(a & b)), int(np.sum(a & ~b)), int(np.sum(~a & b)), int(np.sum(~a & ~b)))
    assert r["difference"] == pytest.approx(a.mean() - b.mean())
    d = r["a_only"] + r["b_only"]
    dev = abs(r["a_only"] - d / 2)
    signs = np.array(list(itertools.product([0, 1], repeat=d))).reshape(-1, d)
    want = float(np.mean(np.abs(signs.sum(1) - d / 2) >= dev - 1e-12)) if d else 1.0
    assert r["p_value"] == pytest.approx(want, rel=1e-12)
  with pytest.raises(ValueError, match="same episodes"):
    stats.paired_comparison([True, False], [True])
