"""Random but valid episodes for the data-layer tests (imported by conftest.py and test modules)."""

import numpy as np

from wmdagger_jax import geometry


def _random_quats(rng, n):
  q = rng.normal(size=(n, 4))
  q /= np.linalg.norm(q, axis=-1, keepdims=True)
  return q.astype(np.float32)


def random_episode(rng, T, H=8, W=6, *, sim_state=True, source="expert", meta=None):
  """A valid episode of T steps with random content (images, unit quaternions, grippers)."""
  K = np.array([[5.0, 0, W / 2], [0, 5.0, H / 2], [0, 0, 1]], np.float32)
  pose = np.concatenate([rng.normal(size=(T, 3)).astype(np.float32), _random_quats(rng, T)], -1)
  action = np.concatenate([rng.normal(size=(T, 3)).astype(np.float32), _random_quats(rng, T),
                           rng.uniform(size=(T, 1)).astype(np.float32)], -1)
  he = np.eye(4, dtype=np.float32)
  he[:3, 3] = [0.0, -0.05, 0.1]
  ep = {
      "image": rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8),
      "pose": pose, "gripper": rng.uniform(size=T).astype(np.float32), "action": action,
      "task": "push", "source": source, "camera": geometry.camera_to_dict(geometry.pinhole(K, H, W)),
      "hand_eye": he,
  }
  if sim_state:
    ep["sim_state"] = {"qpos": rng.normal(size=(T, 9)).astype(np.float32),
                       "qvel": rng.normal(size=(T, 2, 3)).astype(np.float64)}
  if meta is not None:
    ep["meta"] = meta
  return ep

