"""validate_episode on in-memory episodes, normalize_quaternions."""

import numpy as np
import pytest

from wmdagger_jax.data.episodes import episode_length, normalize_quaternions, validate_episode


@pytest.fixture
def ep(make_episode):
  return make_episode(np.random.default_rng(0), 6)


def test_valid_episode_passes_unchanged(ep):
  assert validate_episode(ep, name="a") is ep
  assert episode_length(ep) == 6


@pytest.mark.parametrize("change,pattern", [
    (lambda e: e.pop("action"), r"episode 'x': field 'action': missing"),
    (lambda e: e.update(extra=1), r"field 'extra': unknown key"),
    (lambda e: e.update(pose=e["pose"].astype(np.float64)), r"field 'pose': expected dtype float32, got float64"),
    (lambda e: e.update(gripper=e["gripper"][:5]), r"field 'gripper': expected shape \[6\], got \[5\]"),
    (lambda e: e.update(action=e["action"][:, :7]), r"field 'action': expected shape \[6, 8\], got \[6, 7\]"),
    (lambda e: e.update(image=e["image"].astype(np.float32)), r"field 'image': expected dtype uint8"),
    (lambda e: e.update(task=3), r"field 'task': expected a str"),
    (lambda e: e.update(meta={"x": object()}), r"field 'meta': expected a JSON-able dict"),
    (lambda e: e.update(meta={"x": float("nan")}), r"field 'meta': expected a JSON-able dict"),
    (lambda e: e.update(reward=np.zeros(6, np.float64)), r"field 'reward': expected dtype float32"),
    (lambda e: e["sim_state"].update(s=np.array(["a"] * 6)), r"field 'sim_state.s': expected a numeric array"),
    (lambda e: e["sim_state"]["qpos"].__setitem__((5, 0), np.nan), r"field 'sim_state.qpos' at step 5"),
    (lambda e: e["action"].__setitem__((4, slice(3, 7)), 0.9), r"field 'action' at step 4: expected a unit quaternion"),
])
def test_invalid_fields_named(ep, change, pattern):
  change(ep)
  with pytest.raises(ValueError, match=pattern):
    validate_episode(ep, name="x")


def test_min_length(ep):
  validate_episode(ep, min_length=6)
  with pytest.raises(ValueError, match=r"field 'image': expected at least 7 steps, got T = 6"):
    validate_episode(ep, min_length=7)


def test_quaternion_tolerance_and_explicit_normalisation(ep):
  ep["pose"][2, 3:7] *= 1.01  # |q| = 1.01: outside the default 1e-3, inside 2e-2
  with pytest.raises(ValueError, match=r"field 'pose' at step 2: expected a unit quaternion .* got \|q\| = 1.010000"):
    validate_episode(ep)
  validate_episode(ep, quat_tol=2e-2)
  fixed = normalize_quaternions(ep)
  validate_episode(fixed, quat_tol=1e-6)
  np.testing.assert_allclose(fixed["pose"][2, 3:7], ep["pose"][2, 3:7] / 1.01, rtol=1e-6)
  np.testing.assert_array_equal(fixed["pose"][:, :3], ep["pose"][:, :3])
  assert fixed["pose"] is not ep["pose"] and np.linalg.norm(ep["pose"][2, 3:7]) > 1.005  # input untouched
  ep["action"][0, 3:7] = 0
  with pytest.raises(ValueError, match="zero quaternion"):
    normalize_quaternions(ep)


def test_heavy_imports_are_lazy():
  """The GPU image lacks tfds: importing the data modules must not import it (nor zarr)."""
  import subprocess
  import sys
  code = ("import sys; import wmdagger_jax.data.rlds, wmdagger_jax.data.windows, wmdagger_jax.data.loader, "
          "wmdagger_jax.data.umi, wmdagger_jax.data.tfrecord; "
          "print(sorted(m for m in ('tensorflow_datasets', 'zarr', 'imagecodecs', 'array_record') if m in sys.modules))")
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
  assert out.returncode == 0, out.stderr[-2000:]
  assert out.stdout.strip() == "[]"
