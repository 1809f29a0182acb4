"""Rectified flow: interpolation, target, timestep sampling/weights, Euler/Heun integration."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from wmdagger_jax import flow


def test_interpolation_endpoints_and_target():
  rng = np.random.default_rng(0)
  x, eps = rng.normal(size=(3, 4, 5)).astype(np.float32), rng.normal(size=(3, 4, 5)).astype(np.float32)
  np.testing.assert_allclose(flow.interpolate(x, eps, jnp.zeros(3)), x, atol=1e-7)
  np.testing.assert_allclose(flow.interpolate(x, eps, jnp.ones(3)), eps, atol=1e-7)
  lam = np.array([0.1, 0.5, 0.9], np.float32)
  np.testing.assert_allclose(flow.interpolate(x, eps, lam), (1 - lam[:, None, None]) * x + lam[:, None, None] * eps,
                             atol=1e-6)
  # The target is the derivative dz/dlambda (finite difference of the path).
  h = 1e-3
  fd = (flow.interpolate(x, eps, lam + h) - flow.interpolate(x, eps, lam - h)) / (2 * h)
  np.testing.assert_allclose(fd, flow.velocity_target(x, eps), atol=2e-3)
  with pytest.raises(ValueError, match="prefix"):
    flow.interpolate(x, eps, jnp.zeros(4))


def test_loss_at_the_ends():
  """At lambda -> 0 the interpolant is the data; an oracle predicting eps - x has zero loss; predicting
  0 costs E|eps - x|^2 = 2 per element for x, eps ~ N(0, 1) independent."""
  rng = np.random.default_rng(1)
  x, eps = rng.normal(size=(512, 64)).astype(np.float32), rng.normal(size=(512, 64)).astype(np.float32)
  assert float(flow.flow_loss(eps - x, x, eps).max()) == 0.0
  np.testing.assert_allclose(float(flow.flow_loss(np.zeros_like(x), x, eps).mean()), 2.0, rtol=0.03)
  # Given z at lambda=1 (= eps) the optimal prediction without knowing x is eps - E[x] = eps: loss 1.
  np.testing.assert_allclose(float(flow.flow_loss(flow.interpolate(x, eps, 1.0), x, eps).mean()), 1.0, rtol=0.03)
  w = np.array([2.0] * 512, np.float32)
  np.testing.assert_allclose(flow.flow_loss(np.zeros_like(x), x, eps, w), 2 * flow.flow_loss(np.zeros_like(x), x, eps),
                             rtol=1e-6)


def test_timestep_distributions():
  lam = np.asarray(flow.sample_timesteps(jax.random.key(0), (20000,), "logit_normal", 0.5, 0.8))
  logit = np.log(lam / (1 - lam))
  assert stats.kstest(logit, stats.norm(0.5, 0.8).cdf).pvalue > 1e-3
  u = np.asarray(flow.sample_timesteps(jax.random.key(1), (20000,), "uniform"))
  assert stats.kstest(u, stats.uniform().cdf).pvalue > 1e-3
  # w(lambda) = logit-normal density: matches scipy's logit-normal pdf and integrates to 1.
  grid = np.linspace(1e-4, 1 - 1e-4, 20001)
  w = np.asarray(flow.loss_weight(grid, "logit_normal", 0.5, 0.8))
  ref = stats.norm(0.5, 0.8).pdf(np.log(grid / (1 - grid))) / (grid * (1 - grid))
  np.testing.assert_allclose(w, ref, rtol=1e-3, atol=1e-6)
  np.testing.assert_allclose(np.trapezoid(w, grid), 1.0, atol=1e-3)
  assert np.all(np.asarray(flow.loss_weight(grid[:5], "none")) == 1.0)
  with pytest.raises(ValueError):
    flow.sample_timesteps(jax.random.key(0), (2,), "beta")


def test_euler_exact_for_constant_velocity():
  """dz/dlambda = c: z_0 = z_1 - c, exactly, for any number of steps (also with a shifted grid)."""
  z1 = jnp.array([1.0, -2.0, 3.0])
  c = jnp.array([0.5, 1.5, -1.0])
  for n, shift in ((1, 1.0), (3, 1.0), (7, 3.0)):
    out = jax.jit(lambda z: flow.euler_sample(lambda z, lam: jnp.broadcast_to(c, z.shape), z, n, shift))(z1)
    np.testing.assert_allclose(out, z1 - c, atol=1e-6)
  # The rectified-flow oracle v = (z - x) / lambda (straight path to x) is integrated exactly too.
  x = jnp.array([0.3, 0.2, -0.7])
  out = flow.euler_sample(lambda z, lam: (z - x) / jnp.maximum(lam, 1e-9), z1, 4)
  np.testing.assert_allclose(out, x, atol=1e-5)


def test_heun_second_order():
  """dz/dlambda = z (z(lambda) = z_1 e^{lambda - 1}, so z_0 = z_1 / e): Euler's error halves when the
  steps double (1st order), Heun's quarters (2nd order) and is much smaller."""
  z1 = jnp.ones(())
  exact = float(np.exp(-1.0))
  err = {}
  for name, fn in (("euler", flow.euler_sample), ("heun", flow.heun_sample)):
    err[name] = [abs(float(fn(lambda z, lam: z, z1, n)) - exact) for n in (8, 16, 32)]
  e, h = np.array(err["euler"]), np.array(err["heun"])
  np.testing.assert_allclose(e[:-1] / e[1:], 2.0, rtol=0.1)
  np.testing.assert_allclose(h[:-1] / h[1:], 4.0, rtol=0.1)
  assert h[0] < e[0] / 10
  # Heun on a linear-in-lambda field dz/dlambda = lambda is exact: z_0 = z_1 - 1/2.
  np.testing.assert_allclose(float(flow.heun_sample(lambda z, lam: lam * jnp.ones_like(z), z1, 3)), 0.5, atol=1e-6)
