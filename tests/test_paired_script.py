"""bench/paired.py: methods of several runs paired on the same episodes, against numpy counts; it
refuses runs whose episodes start from other initial states."""

import json
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "bench"))
import paired  # noqa: E402


def _write(path, flags, seed=12345):
  path.parent.mkdir(parents=True, exist_ok=True)
  n = len(next(iter(flags.values())))
  path.write_text(json.dumps({"seed": seed, "num_episodes": n, "methods": {
      m: {"success": [bool(x) for x in f], "length": [1] * n} for m, f in flags.items()}}))
  return path


def test_cross_run_pairs_match_numpy(tmp_path, capsys):
  r = np.random.default_rng(0)
  bc = r.random(50) < 0.4
  one = {"bc": bc, "wm": r.random(50) < 0.6}
  two = {"bc": bc ^ (r.random(50) < 0.1), "oracle": r.random(50) < 0.8}
  p1, p2 = _write(tmp_path / "a" / "results.json", one), _write(tmp_path / "b" / "results.json", two)
  out = paired.main([str(p1), str(p2), "--reference", "a:wm"])
  assert json.loads(capsys.readouterr().out) == json.loads(json.dumps(out))
  ref = one["wm"]
  for key, f in (("a:bc", one["bc"]), ("b:bc", two["bc"]), ("b:oracle", two["oracle"])):
    c = out["paired"][key]
    assert (c["a_only"], c["b_only"], c["both"]) == (int(np.sum(f & ~ref)), int(np.sum(~f & ref)), int(np.sum(f & ref)))
    assert out["success"][key] == int(f.sum())
  assert out["solved_by_none"] == int(np.sum(~(one["bc"] | one["wm"] | two["bc"] | two["oracle"])))
  assert out["bc_agreement_with_first_run"] == {"a": 1.0, "b": round(float(np.mean(one["bc"] == two["bc"])), 4)}
  assert out["reference"] == "a:wm" and "a:wm" not in out["paired"]


def test_refuses_runs_of_other_initial_states(tmp_path):
  p1 = _write(tmp_path / "a" / "results.json", {"bc": [True, False]})
  p2 = _write(tmp_path / "b" / "results.json", {"bc": [True, False]}, seed=1)
  with pytest.raises(ValueError, match=r"eval seed / episodes \(1, 2\) differ .* cannot be paired"):
    paired.load_runs([p1, p2])
  with pytest.raises(ValueError, match="reference 'a:dmd' is not among"):
    paired.main([str(p1), "--reference", "a:dmd"])


def test_goal_coverage_table_by_brute_force():
  """bench/goal_coverage.py's per-bin success rates against a loop over the episodes."""
  import goal_coverage  # noqa: PLC0415  (bench/, on the path above)
  r = np.random.default_rng(2)
  ang = r.uniform(-45, 45, 300)
  demo = np.array([-20.0, 10.0, 31.0])
  ok = r.random(300) < (ang > -20)  # a direction the demos cover less fails more
  out = goal_coverage.coverage_table({"m": ok}, ang, demo)
  for i, lo in enumerate(range(-45, 45, 15)):
    sel = [j for j in range(300) if lo <= ang[j] < lo + 15]
    assert out["angle_bin_episodes"][i] == len(sel)
    assert out["success_by_angle"]["m"][i] == pytest.approx(np.mean(ok[sel]), abs=5e-4)
  near = [min(abs(a - d) for d in demo) for a in ang]
  for i, (lo, hi) in enumerate([(0, 5), (5, 10), (10, 15), (15, 90)]):
    sel = [j for j in range(300) if lo <= near[j] < hi]
    assert out["nearest_demo_bin_episodes"][i] == len(sel)
    if sel:
      assert out["success_by_nearest_demo"]["m"][i] == pytest.approx(np.mean(ok[sel]), abs=5e-4)


def test_demo_selection_bins_by_brute_force():
  """bench/demo_selection.py's count of evaluation episodes by their distance from the nearest demo's
  direction against a loop over the episodes (bins 0-5, 5-10, 10-15, 15-90 degrees)."""
  import demo_selection  # noqa: PLC0415  (bench/, on the path above)
  r = np.random.default_rng(5)
  ang = r.uniform(-45, 45, 400)
  demo = np.array([-30.0, 2.0, 31.0, 33.0])
  got = demo_selection.nearest_demo_bins(ang, demo)
  near = [min(abs(a - d) for d in demo) for a in ang]
  assert got == [sum(lo <= x < hi for x in near) for lo, hi in [(0, 5), (5, 10), (10, 15), (15, 90)]]
  assert sum(got) == 400 and got[3] > 0  # the gap between 2 and 31 degrees leaves episodes over 15


def test_goal_visibility_table_by_brute_force():
  """bench/goal_visibility.py's counts by the target zone's share of the first frame and, in view, by the
  goal's side, against loops over the episodes."""
  import goal_visibility  # noqa: PLC0415  (bench/, on the path above)
  r = np.random.default_rng(3)
  share = np.where(r.random(300) < 0.1, 0.0, r.uniform(0, 0.08, 300))
  ang = r.uniform(-45, 45, 300)
  ok = (share > 0.01) & (r.random(300) < 0.8)
  out = goal_visibility.visibility_table({"m": ok}, share, ang)
  edges = goal_visibility.ZONE_EDGES
  for i in range(len(edges) - 1):
    sel = [j for j in range(300) if edges[i] <= share[j] < edges[i + 1]]
    assert out["episodes_by_zone_share"][i] == len(sel)
    assert out["successes_by_zone_share"]["m"][i] == sum(ok[j] for j in sel)
  seen_neg = [j for j in range(300) if share[j] >= edges[1] and ang[j] < -15]
  seen_rest = [j for j in range(300) if share[j] >= edges[1] and ang[j] >= -15]
  assert list(out["episodes_by_side"].values()) == [len(seen_neg), len(seen_rest)]
  assert list(out["successes_by_side"]["m"].values()) == [sum(ok[j] for j in seen_neg), sum(ok[j] for j in seen_rest)]
  assert out["successes_by_zone_share"]["m"][0] == 0  # a zone out of view: no success drawn here
  from wmdagger_jax.aggregation import objects  # the classes it counts are push's zone and bag
  names = objects.task_colour_classes("push").names
  assert names[goal_visibility.ZONE - 1] == "target_zone" and names[goal_visibility.BAG - 1] == "p*"


def test_expert_steps_table_and_visibility_by_brute_force():
  """bench/expert_steps.py: its per-bin counts of the expert's steps and the methods' outcomes, and the
  share of frames with the zone / bag not visible up to the expert's success, against loops."""
  import expert_steps  # noqa: PLC0415  (bench/, on the path above)
  from wmdagger_jax.aggregation import objects
  r = np.random.default_rng(5)
  n, limit = 200, 50
  steps = np.where(r.random(n) < 0.1, -1, r.integers(10, 2 * limit, n))
  ang = r.uniform(-45, 45, n)
  ok = r.random(n) < 0.6
  length = np.where(ok, r.integers(5, limit, n), limit)
  bins = np.array([-45, -15, 15, 45])
  out = expert_steps.steps_table(steps, limit, ang, {"m": ok}, {"m": length}, bins)
  assert out["limit"] == limit
  for b, row in enumerate(out["bins"]):
    sel = [i for i in range(n) if bins[b] <= ang[i] < bins[b + 1] or (b == len(bins) - 2 and ang[i] == bins[-1])]
    solved = [i for i in sel if steps[i] > 0]
    slow = [i for i in sel if steps[i] < 0 or steps[i] > 0.8 * limit]
    assert row["episodes"] == len(sel)
    assert row["expert_within_limit"] == sum(steps[i] <= limit for i in solved)
    assert row["expert_at_all"] == len(solved)
    assert row["expert_median_steps"] == float(np.median([steps[i] for i in solved]))
    assert row["expert_max_steps"] == max(steps[i] for i in solved)
    assert row["expert_slow"] == len(slow)
    m = row["methods"]["m"]
    assert m["successes"] == sum(ok[i] for i in sel)
    assert m["median_steps_when_solved"] == float(np.median([length[i] for i in sel if ok[i]]))
    assert m["failures"] == sum(not ok[i] for i in sel)
    assert m["failures_from_slow_states"] == sum(not ok[i] for i in slow)

  classes = objects.task_colour_classes("push")
  zone_rgb = np.round(255 * classes.palette[list(classes.label).index(1)]).astype(np.uint8)
  bag_rgb = np.round(255 * classes.palette[list(classes.label).index(2)]).astype(np.uint8)
  images = np.zeros((3, 10, 16, 16, 3), np.uint8)  # black: no class
  images[:, :, :8, :8] = zone_rgb  # a quarter of the image: the zone in view ...
  images[0, 2:5] = 0  # ... but in frames 2-4 of episode 0
  images[1, :, 8:, 8:] = bag_rgb  # the bag in view in episode 1 only
  images[2, 7:] = 0  # episode 2 (never solved): zone gone in its last 3 of 10 frames
  vis = expert_steps.visibility_along_path(images, np.array([6, 4, -1]), classes)
  np.testing.assert_allclose(vis["zone_not_visible"], [3 / 6, 0.0, 3 / 10])
  np.testing.assert_allclose(vis["bag_not_visible"], [1.0, 0.0, 1.0])
