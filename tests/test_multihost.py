"""The multi-host path on CPUs: 2 processes wired through jax.distributed on localhost by
launch/local_multiprocess.sh give the same training losses, parameters and synthesised clips as one
process with the same number of (fake) devices."""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.slow  # ~1.5 min of two JAX start-ups and compiles; `pytest -m slow`

ROOT = pathlib.Path(__file__).resolve().parents[1]
WORKER = ROOT / "tests" / "helpers" / "multihost_worker.py"


def _env(**extra):
  env = {k: v for k, v in os.environ.items() if not k.startswith("WMDAGGER_")}
  env.update(JAX_PLATFORMS="cpu", **extra)
  return env


@pytest.fixture(scope="module")
def results(tmp_path_factory):
  d = tmp_path_factory.mktemp("multihost")
  single = subprocess.run([sys.executable, str(WORKER), str(d / "one.json")], cwd=ROOT, capture_output=True,
                          text=True, timeout=600, env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"))
  assert single.returncode == 0, single.stderr[-3000:]
  multi = subprocess.run(["bash", str(ROOT / "launch" / "local_multiprocess.sh"), "2", "--", sys.executable,
                          str(WORKER), str(d / "two.json")], cwd=ROOT, capture_output=True, text=True, timeout=600,
                         env=_env(NUM_DEVICES="1", LOG_DIR=str(d / "logs")))
  logs = "".join(p.read_text()[-2000:] for p in sorted((d / "logs").glob("*.log")))
  assert multi.returncode == 0, multi.stderr[-2000:] + logs
  return json.loads((d / "one.json").read_text()), json.loads((d / "two.json").read_text())


def test_two_processes_see_one_global_mesh(results):
  one, two = results
  assert (one["process_count"], one["device_count"]) == (1, 2)
  assert (two["process_count"], two["device_count"]) == (2, 2)


def test_training_steps_match_single_process(results):
  one, two = results
  np.testing.assert_allclose(two["losses"], one["losses"], rtol=1e-5)
  np.testing.assert_allclose(two["w"], one["w"], rtol=1e-4, atol=1e-6)
  assert one["losses"][0] != one["losses"][2]  # the steps changed the parameters


def test_sharded_synthesis_matches_single_process(results):
  one, two = results
  assert two["frames_shape"] == one["frames_shape"] == [6, 4, 16, 16, 3]
  diff = np.abs(np.asarray(two["frames"]) - np.asarray(one["frames"]))
  assert diff.max() <= 1, diff.max()  # uint8 frames: at most one level of float rounding
  assert one["frames_sum"] > 0 and len(set(one["frames"])) > 10  # real images, not a constant
  assert abs(two["frames_sum"] - one["frames_sum"]) <= one["frames_sum"] * 1e-4
