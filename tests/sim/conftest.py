"""mujoco reads MUJOCO_GL when it is imported: pick OSMesa (works on this CPU machine) before any
test module imports mujoco, unless the caller chose a backend."""

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import wmdagger_jax.sim  # noqa: E402,F401  (sets the XLA:CPU flags before JAX starts)
