"""The install: constraints.txt pins every declared dependency at a version pyproject.toml allows, the
README's test command (what CI runs) uses it, the [cuda] extra exists, and importing the sim prints
nothing (MJX's "Failed to import warp" lines are dropped, and only those)."""

import importlib.util
import pathlib
import re
import subprocess
import sys
import tomllib

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = pathlib.Path(__file__).resolve().parents[1]
PINNED_EXTRAS = ("test", "umi")  # what the README's commands install; cuda and parity resolve around the pins


def _pyproject():
  return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _constraints() -> dict[str, str]:
  pins = {}
  for line in (ROOT / "constraints.txt").read_text().splitlines():
    line = line.split("#", 1)[0].strip()
    if line:
      name, sep, version = line.partition("==")
      assert sep and version, f"constraints.txt: {line!r} is not NAME==VERSION"
      pins[canonicalize_name(name)] = version
  return pins


def test_constraints_pin_every_declared_dependency():
  project, pins = _pyproject()["project"], _constraints()
  reqs = [Requirement(r) for r in project["dependencies"]]
  reqs += [Requirement(r) for extra in PINNED_EXTRAS for r in project["optional-dependencies"][extra]]
  for req in reqs:
    name = canonicalize_name(req.name)
    assert name in pins, f"{req.name} ({req}) is declared in pyproject.toml but not pinned in constraints.txt"
    assert req.specifier.contains(pins[name], prereleases=True), f"constraints.txt pins {name}=={pins[name]}, outside {req}"
  assert canonicalize_name("wmdagger_jax") not in pins  # the project itself is never pinned


def test_ci_test_command_uses_the_constraints():
  readme = (ROOT / "README.md").read_text()
  block = readme.split("<!-- test-command -->", 1)[1].split("```", 2)[1]
  assert re.search(r"pip install -c constraints\.txt -e \"\.\[test,umi\]\"", block), block
  if re.search(r"pytest .* -n \d", block):  # xdist workers: the plugin comes with the test extra
    test_extra = {canonicalize_name(Requirement(r).name) for r in _pyproject()["project"]["optional-dependencies"]["test"]}
    assert "pytest-xdist" in test_extra, block


def test_declared_extras_and_imports():
  extras = _pyproject()["project"]["optional-dependencies"]
  assert any(Requirement(r).name == "jax" and "cuda12" in Requirement(r).extras for r in extras["cuda"])
  deps = {canonicalize_name(Requirement(r).name) for r in _pyproject()["project"]["dependencies"]}
  assert "google-crc32c" in deps  # wmdagger_jax.data.tfrecord imports google_crc32c


def test_drop_warp_absent_keeps_everything_else():
  from wmdagger_jax.sim import mujoco_import
  text = ("Failed to import warp: No module named 'warp'\nsomething else\n"
          "Failed to import mujoco_warp: No module named 'warp'\nFailed to import warp: CUDA driver too old\n")
  assert mujoco_import.drop_warp_absent(text) == "something else\nFailed to import warp: CUDA driver too old\n"


@pytest.mark.skipif(importlib.util.find_spec("warp") is not None, reason="warp is installed: mjx prints nothing")
def test_sim_import_prints_nothing():
  r = subprocess.run([sys.executable, "-c", "import wmdagger_jax.sim.env, mujoco.mjx"], cwd=ROOT, capture_output=True,
                     text=True, timeout=300)
  assert r.returncode == 0 and r.stdout == "", r.stdout + r.stderr
  assert "warp" not in r.stderr
  # and MJX itself does print it, so the test above means something
  r = subprocess.run([sys.executable, "-c", "import mujoco.mjx"], cwd=ROOT, capture_output=True, text=True, timeout=300)
  assert "Failed to import warp: No module named 'warp'" in r.stdout
