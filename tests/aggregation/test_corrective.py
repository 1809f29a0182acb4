"""Corrective action synthesis: direction sampling vs rejection sampling, recovery paths by hand."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from wmdagger_jax import geometry
from wmdagger_jax.aggregation import corrective


def _angles_deg(v, m):
  m = m / np.linalg.norm(m, axis=-1, keepdims=True)
  return np.degrees(np.arccos(np.clip(np.sum(v * m, -1), -1.0, 1.0)))


def _azimuth(v, m):
  """Azimuth of v about axis m in an independent frame (Gram-Schmidt on a fixed vector)."""
  m = m / np.linalg.norm(m)
  ref = np.array([0.3, -0.7, 0.6]) if abs(m @ np.array([0.3, -0.7, 0.6])) < 0.9 else np.array([1.0, 0, 0])
  e1 = ref - (ref @ m) * m
  e1 /= np.linalg.norm(e1)
  e2 = np.cross(m, e1)
  return np.arctan2(v @ e2, v @ e1) % (2 * np.pi)


def _rejection(rng, m, min_angle, n):
  """Brute-force reference: uniform sphere points, keep those at >= min_angle from m."""
  out = []
  while sum(len(o) for o in out) < n:
    x = rng.normal(size=(4 * n, 3))
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    out.append(x[_angles_deg(x, np.broadcast_to(m, x.shape)) >= min_angle])
  return np.concatenate(out)[:n]


@pytest.mark.parametrize("min_angle", [120.0, 90.0, 0.0, 150.0])
@pytest.mark.parametrize("motion", [(0.0, 0.0, 0.02), (0.01, -0.03, 0.005), (-1.0, 0.0, 0.0)])
def test_directions_match_rejection_sampling(min_angle, motion):
  n = 4000
  m = np.asarray(motion, np.float64)
  v = np.asarray(corrective.sample_deviation_directions(
      jax.random.key(0), jnp.tile(jnp.asarray(m, jnp.float32), (n, 1)), min_angle), np.float64)
  np.testing.assert_allclose(np.linalg.norm(v, axis=-1), 1.0, atol=1e-5)
  ang = _angles_deg(v, np.broadcast_to(m, v.shape))
  assert ang.min() >= min_angle - 1e-3
  ref = _rejection(np.random.default_rng(1), m, min_angle, n)
  cos_m = lambda x: x @ (m / np.linalg.norm(m))  # noqa: E731
  assert stats.ks_2samp(cos_m(v), cos_m(ref)).pvalue > 1e-3
  az = _azimuth(v, m)
  assert stats.ks_2samp(az, _azimuth(ref, m)).pvalue > 1e-3
  assert stats.kstest(az / (2 * np.pi), "uniform").pvalue > 1e-3
  # Covers the cap: the extremes of cos are reached.
  c_max = np.cos(np.radians(min_angle))
  assert cos_m(v).min() < -1 + 0.01 * (c_max + 1) and cos_m(v).max() > c_max - 0.01 * (c_max + 1)


def test_ks_would_catch_uniform_angle_sampling():
  """The statistical check has power: angles drawn uniform (not cos uniform) are rejected."""
  rng = np.random.default_rng(2)
  m = np.array([0.0, 0.0, 1.0])
  ref = _rejection(rng, m, 120.0, 4000)
  wrong = np.cos(np.radians(rng.uniform(120.0, 180.0, 4000)))
  assert stats.ks_2samp(wrong, ref @ m).pvalue < 1e-6


def test_directions_batch_of_mixed_motions_and_zero_motion():
  rng = np.random.default_rng(3)
  motion = rng.normal(size=(5000, 3)) * rng.uniform(0, 0.05, (5000, 1))
  motion[:2500] = 0.0  # the expert pauses: uniform on the sphere
  v = np.asarray(corrective.sample_deviation_directions(jax.random.key(4), jnp.asarray(motion, jnp.float32),
                                                        120.0))
  assert np.all(_angles_deg(v[2500:], motion[2500:]) >= 120.0 - 1e-3)
  z = v[:2500]
  for axis in np.eye(3):  # every coordinate of a uniform unit vector is uniform in [-1, 1]
    assert stats.kstest((z @ axis + 1) / 2, "uniform").pvalue > 1e-3


def test_direction_errors():
  with pytest.raises(ValueError, match="next_motion"):
    corrective.sample_deviation_directions(jax.random.key(0), jnp.zeros(3), 120.0)
  with pytest.raises(ValueError, match="min_angle_deg"):
    corrective.sample_deviation_directions(jax.random.key(0), jnp.ones((2, 3)), 200.0)


def test_recovery_actions_by_hand():
  q = np.array([0.5, 0.5, -0.5, 0.5], np.float32)
  pivot = np.array([1.0, 2.0, 3.0, *q, 0.25], np.float32)
  a = np.asarray(corrective.recovery_actions(pivot, np.array([0.0, 1.0, 0.0]), 0.1, 3))
  assert a.shape == (6, 8)
  expected_y = [2.1, 2.2, 2.3, 2.2, 2.1, 2.0]  # deviation j=1..3, recovery back to the pivot
  np.testing.assert_allclose(a[:, 1], expected_y, atol=1e-6)
  np.testing.assert_array_equal(a[:, 0], 1.0)
  np.testing.assert_array_equal(a[:, 2], 3.0)
  np.testing.assert_array_equal(a[:, 3:7], np.tile(q, (6, 1)))
  np.testing.assert_array_equal(a[:, 7], 0.25)
  np.testing.assert_array_equal(a[-1], pivot)
  steps = np.linalg.norm(np.diff(np.concatenate([pivot[None], a])[:, :3], axis=0), axis=-1)
  np.testing.assert_allclose(steps, 0.1, atol=1e-6)  # every action moves one step length


def test_recovery_ends_exactly_at_pivot_vmapped():
  rng = np.random.default_rng(5)
  n = 256
  t = rng.normal(size=(n, 3))
  q = rng.normal(size=(n, 4))
  q /= np.linalg.norm(q, axis=-1, keepdims=True)
  pivots = np.concatenate([t, q, rng.uniform(size=(n, 1))], -1).astype(np.float32)
  dirs = corrective.sample_deviation_directions(jax.random.key(6), jnp.asarray(rng.normal(size=(n, 3))), 120.)
  for rot in (0.0, 10.0):
    axes = jnp.asarray(rng.normal(size=(n, 3)) / np.sqrt(3))
    axes = axes / jnp.linalg.norm(axes, axis=-1, keepdims=True)
    out = jax.vmap(lambda p, d, ax: corrective.recovery_actions(p, d, 0.013, 5, rotation_axis=ax,
                                                                rotation_deg=rot))(pivots, dirs, axes)
    np.testing.assert_array_equal(np.asarray(out[:, -1]), pivots)
    # Deviation peak: k steps out along v_d.
    np.testing.assert_allclose(np.asarray(out[:, 4, :3]), pivots[:, :3] + 5 * 0.013 * np.asarray(dirs),
                               atol=1e-5)


def test_rotational_deviation_angles():
  pivot = np.array([0, 0, 0, 1, 0, 0, 0, 1], np.float32)
  a = np.asarray(corrective.recovery_actions(pivot, np.array([1.0, 0, 0]), 0.01, 4,
                                             rotation_axis=np.array([0, 0, 1.0]), rotation_deg=8.0))
  ang = np.degrees(np.linalg.norm(np.asarray(geometry.quat_to_axis_angle(jnp.asarray(a[:, 3:7]))), axis=-1))
  np.testing.assert_allclose(ang, [2, 4, 6, 8, 6, 4, 2, 0], atol=1e-3)


def test_mean_step_length_brute_force():
  rng = np.random.default_rng(7)
  eps = [{"action": rng.normal(size=(t, 8)).astype(np.float32)} for t in (5, 9, 2)]
  d = [np.sqrt(sum((e["action"][i + 1, j] - e["action"][i, j]) ** 2 for j in range(3)))
       for e in eps for i in range(len(e["action"]) - 1)]
  assert corrective.mean_step_length(eps) == pytest.approx(np.mean(d), rel=1e-6)
  with pytest.raises(ValueError, match="no motion"):
    corrective.mean_step_length([{"action": np.zeros((4, 8))}])


def test_sample_pivots_range_and_coverage():
  lengths = [10, 3, 20]
  context, horizon = 3, 4
  ep, pv = corrective.sample_pivots(jax.random.key(8), lengths, 20000, context, horizon)
  ep, pv = np.asarray(ep), np.asarray(pv)
  valid = {(e, m) for e, t in enumerate(lengths) for m in range(context - 1, t - horizon)}
  drawn = set(zip(ep.tolist(), pv.tolist()))
  assert drawn == valid  # every valid pair drawn, nothing else (episode 1 is too short)
  counts = np.array([np.sum((ep == e) & (pv == m)) for e, m in sorted(valid)])
  assert stats.chisquare(counts).pvalue > 1e-3  # uniform over pairs
  with pytest.raises(ValueError, match="long enough"):
    corrective.sample_pivots(jax.random.key(0), [4, 5], 3, 3, 4)


def test_synthesize_plan_shapes_and_constraint():
  rng = np.random.default_rng(9)
  eps = []
  for t in (12, 15):
    pos = np.cumsum(rng.normal(scale=0.01, size=(t, 3)), 0).astype(np.float32)
    q = np.tile([1, 0, 0, 0], (t, 1)).astype(np.float32)
    act = np.concatenate([np.roll(pos, -1, 0), q, np.ones((t, 1))], -1).astype(np.float32)
    eps.append({"pose": np.concatenate([pos, q], -1), "gripper": np.ones(t, np.float32), "action": act})
  plan = corrective.synthesize_plan(jax.random.key(10), eps, 300, 4, min_angle_deg=120.0, context=2,
                                    horizon=3)
  assert plan.actions.shape == (300, 8, 8)
  for i in range(300):
    e, m = plan.episode[i], plan.pivot[i]
    assert 1 <= m <= len(eps[e]["action"]) - 4
    motion = eps[e]["action"][m + 1, :3] - eps[e]["pose"][m, :3]
    assert _angles_deg(plan.direction[i][None], motion[None])[0] >= 120.0 - 1e-3
    np.testing.assert_array_equal(plan.actions[i, -1, :7], eps[e]["pose"][m])
  assert plan.step_length == pytest.approx(corrective.mean_step_length(eps))


def test_mixed_deviation_sizes():
  """scale_min < 1: each clip's deviation reaches k * s * u from the pivot, u uniform in [scale_min, 1]
  (checked by distance and by a KS test), inside the workspace; scale_min = 1 is the paper's plan."""
  from scipy import stats
  rng = np.random.default_rng(9)
  t = 40
  pos = (np.cumsum(rng.normal(scale=0.01, size=(t, 3)), 0) + [0, 0, 0.1]).astype(np.float32)
  q = np.tile([1, 0, 0, 0], (t, 1)).astype(np.float32)
  act = np.concatenate([np.roll(pos, -1, 0), q, np.ones((t, 1))], -1).astype(np.float32)
  eps = [{"pose": np.concatenate([pos, q], -1), "gripper": np.ones(t, np.float32), "action": act}]
  kw = dict(min_angle_deg=120.0, context=2, horizon=3, step_length=0.01)
  paper = corrective.synthesize_plan(jax.random.key(3), eps, 400, 4, **kw)
  np.testing.assert_allclose(paper.deviation_scale, 1.0)
  mixed = corrective.synthesize_plan(jax.random.key(3), eps, 400, 4, scale_min=0.25, **kw)
  np.testing.assert_array_equal(mixed.pivot, paper.pivot)  # the same pivots, other sizes
  reach = np.linalg.norm(mixed.actions[:, 3, :3] - mixed.pivot_action[:, :3], axis=-1)  # a'_k
  np.testing.assert_allclose(reach, 4 * 0.01 * mixed.deviation_scale, rtol=1e-4)
  assert stats.kstest((mixed.deviation_scale - 0.25) / 0.75, "uniform").pvalue > 0.01
  box = (np.array([-1, -1, 0.09], np.float32), np.array([1, 1, 1], np.float32))  # floor 1 cm under the start
  boxed = corrective.synthesize_plan(jax.random.key(3), eps, 400, 4, scale_min=0.25, workspace=box, **kw)
  floor = np.minimum(0.09, boxed.pivot_action[:, 2:3])  # the box widened to hold each pivot
  assert np.all(boxed.actions[..., 2] >= floor - 1e-6)
  assert np.all(boxed.step_scale <= boxed.deviation_scale + 1e-6)
  with pytest.raises(ValueError, match="deviation_scale_min"):
    corrective.synthesize_plan(jax.random.key(3), eps, 4, 4, scale_min=0.0, **kw)


def test_feasible_directions_match_rejection_in_the_box():
  """Near the table (the box floor 2 cm below the pivot, reach 3 cm: 42% of the cap is feasible) the
  chosen directions are the cap restricted to directions whose deviation end stays in the box,
  compared with brute-force rejection."""
  n, reach = 3000, 0.03
  m = np.array([0.0, 0.01, 0.02])  # the expert lifts and moves sideways: the cap points down
  lo, hi = np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 1.0])
  pivot = np.array([0.1, 0.0, 0.02])
  v, scale = corrective.feasible_directions(jax.random.key(3), jnp.tile(jnp.asarray(m, jnp.float32), (n, 1)),
                                            jnp.tile(jnp.asarray(pivot, jnp.float32), (n, 1)), reach, 120.0, (lo, hi))
  v, scale = np.asarray(v, np.float64), np.asarray(scale)
  assert (scale == 1.0).all()  # 32 candidates all fail with probability 0.58^32 = 2e-8
  end = pivot + reach * v
  assert (end[:, 2] >= -1e-7).all() and (_angles_deg(v, np.broadcast_to(m, v.shape)) >= 120 - 1e-3).all()
  ref = _rejection(np.random.default_rng(4), m, 120.0, 4 * n)
  ref = ref[pivot[2] + reach * ref[:, 2] >= 0.0][:n]
  for axis in range(3):
    assert stats.ks_2samp(v[:, axis], ref[:, axis]).pvalue > 1e-3, axis
  # Without the box the same cap puts a large share of the ends below the floor (what the box prevents).
  free = np.asarray(corrective.sample_deviation_directions(jax.random.key(3), jnp.tile(jnp.asarray(m, jnp.float32),
                                                                                         (n, 1)), 120.0))
  assert np.mean(pivot[2] + reach * free[:, 2] < 0) > 0.2


def test_feasible_directions_shorten_when_nothing_fits():
  """A pivot in a tight box: no direction of the cap reaches 5 cm, so the step is scaled so the
  deviation ends on the box (numpy: the first wall hit along the direction)."""
  m = np.array([[0.0, 0.0, 0.01]])
  pivot = np.array([[0.0, 0.0, 0.0]])
  lo, hi = np.array([-0.01, -0.01, -0.01]), np.array([0.01, 0.01, 0.01])
  v, scale = corrective.feasible_directions(jax.random.key(0), jnp.asarray(m, jnp.float32),
                                            jnp.asarray(pivot, jnp.float32), 0.05, 120.0, (lo, hi))
  v, s = np.asarray(v[0], np.float64), float(scale[0])
  assert 0 < s < 1
  t_hit = min((hi[i] if v[i] > 0 else lo[i]) / v[i] for i in range(3) if v[i] != 0)  # metres to the first wall
  assert s * 0.05 == pytest.approx(t_hit, rel=1e-4)


def test_synthesize_plan_keeps_every_action_in_the_workspace():
  rng = np.random.default_rng(2)
  t = 30
  pos = (np.array([0.0, 0.0, 0.015]) + np.cumsum(rng.normal(scale=0.004, size=(t, 3)) * [1, 1, 0], 0)).astype(np.float32)
  q = np.tile([1, 0, 0, 0], (t, 1)).astype(np.float32)
  act = np.concatenate([np.roll(pos, -1, 0), q, np.ones((t, 1))], -1).astype(np.float32)
  eps = [{"pose": np.concatenate([pos, q], -1), "gripper": np.ones(t, np.float32), "action": act}]
  box = ((-0.5, -0.5, 0.008), (0.5, 0.5, 0.45))
  plan = corrective.synthesize_plan(jax.random.key(1), eps, 500, 4, min_angle_deg=120.0, context=2, horizon=3,
                                    step_length=0.01, workspace=box)
  a = plan.actions[..., :3]
  assert (a >= np.array(box[0]) - 1e-6).all() and (a <= np.array(box[1]) + 1e-6).all()
  for i in range(500):
    np.testing.assert_array_equal(plan.actions[i, -1, :7], eps[0]["pose"][plan.pivot[i]])
  free = corrective.synthesize_plan(jax.random.key(1), eps, 500, 4, min_angle_deg=120.0, context=2, horizon=3,
                                    step_length=0.01)
  assert (free.actions[..., 2] < box[0][2]).any()  # the box mattered


def test_plan_round_trips_and_plans_of_older_runs_load(tmp_path):
  """corrective.Plan: plan.npz holds one array per field; a plan saved before rotation_axis,
  deviation_scale, step_scale and min_angle_deg existed loads with their neutral values."""
  rng = np.random.default_rng(0)
  pos = np.cumsum(rng.normal(scale=0.01, size=(20, 3)), 0).astype(np.float32)
  q = np.tile([1, 0, 0, 0], (20, 1)).astype(np.float32)
  act = np.concatenate([np.roll(pos, -1, 0), q, np.ones((20, 1))], -1).astype(np.float32)
  eps = [{"pose": np.concatenate([pos, q], -1), "gripper": np.ones(20, np.float32), "action": act}]
  plan = corrective.synthesize_plan(jax.random.key(2), eps, 7, 3, min_angle_deg=90.0, context=2, horizon=3)
  assert isinstance(plan, corrective.Plan) and len(plan) == 7 and plan.deviation_steps == 3
  back = corrective.Plan.load(plan.save(tmp_path / "plan.npz"))
  for f in dataclasses.fields(corrective.Plan):
    np.testing.assert_array_equal(getattr(back, f.name), getattr(plan, f.name))
  old = {k: getattr(plan, k) for k in ("episode", "pivot", "direction", "next_motion", "pivot_action", "actions",
                                       "step_length")}
  np.savez(tmp_path / "old.npz", **old)
  legacy = corrective.Plan.load(tmp_path / "old.npz")
  np.testing.assert_array_equal(legacy.actions, plan.actions)
  assert (legacy.step_scale == 1).all() and (legacy.deviation_scale == 1).all() and (legacy.rotation_axis == 0).all()
  assert np.isnan(legacy.min_angle_deg)
  np.savez(tmp_path / "bad.npz", pivot=plan.pivot)
  with pytest.raises(ValueError, match="not a synthesis plan"):
    corrective.Plan.load(tmp_path / "bad.npz")
  sub = plan.take([5, 0, 5])  # the clips at those rows, in that order; the scalars the plan's
  assert len(sub) == 3
  for f in dataclasses.fields(corrective.Plan):
    full = np.asarray(getattr(plan, f.name))
    want = np.stack([full[5], full[0], full[5]]) if full.ndim else full
    np.testing.assert_array_equal(getattr(sub, f.name), want)
