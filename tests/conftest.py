"""The test suite's entry point: the helpers of tests/helpers/ importable by name, the MuJoCo GL
backend chosen before anything imports mujoco, and the XLA flag that the command line sets
(parallel.configure_xla) set here too, before any test starts JAX."""

import os
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent / "helpers"))

# mujoco reads MUJOCO_GL when it is imported: OSMesa works on this CPU machine (the test of the sim's
# renderer against MuJoCo's own), unless the caller chose a backend
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from wmdagger_jax import parallel  # noqa: E402

parallel.configure_xla()
