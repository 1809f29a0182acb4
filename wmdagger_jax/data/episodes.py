"""The in-memory episode (docs/DESIGN.md) and the one validation every data entry point runs.

An episode is a plain dict with a leading time axis T:

  image    uint8   [T, H, W, 3]  eye-in-hand RGB
  pose     float32 [T, 7]        end-effector (t metres, q wxyz), world frame
  gripper  float32 [T]           opening in [0, 1] (0 closed, 1 open)
  action   float32 [T, 8]        [t, q, g]: the target commanded after observation t
  task     str
  source   "expert" | "play" | "virtual"
  camera   dict                  geometry.camera_to_dict(...) (JSON-able)
  hand_eye float32 [4, 4]        end-effector-from-camera rigid transform
  sim_state (optional) {name: numeric array [T, ...]}  enough to replay the simulator from step t
  meta      (optional) JSON-able dict (success, seed, pivot, similarity, direction, ...)
  reward    (optional) float32 [T]

`validate_episode` raises ValueError naming the episode, the field, the step and what was expected.
Quaternions are never re-normalised silently: `normalize_quaternions` does it when asked.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from wmdagger_jax import geometry

SOURCES = ("expert", "play", "virtual")
REQUIRED = ("image", "pose", "gripper", "action", "task", "source", "camera", "hand_eye")
OPTIONAL = ("sim_state", "meta", "reward")
QUAT_TOL = 1e-3  # accepted | |q| - 1 |

Episode = dict[str, Any]


def episode_length(ep: Episode) -> int:
  """T, the number of steps (the leading axis of `image`)."""
  return int(np.shape(ep["image"])[0])


def is_finite(ep: Episode) -> bool:
  """The episode's simulation stayed finite: pose, gripper, action and every sim_state field (a
  simulated rollout that diverged has NaN / inf there; collect and DAgger drop such episodes)."""
  arrays = [ep["pose"], ep["gripper"], ep["action"], *ep.get("sim_state", {}).values()]
  return all(np.isfinite(np.asarray(a, np.float64)).all() for a in arrays)


def _where(name: str | None) -> str:
  return f"episode {name!r}" if name is not None else "episode"


def _fail(name, field, msg, step=None) -> None:
  at = f" at step {step}" if step is not None else ""
  raise ValueError(f"{_where(name)}: field {field!r}{at}: {msg}")


def _check_array(name, field, x, dtype, trailing, T) -> np.ndarray:
  """x must be an ndarray of `dtype` with shape [T, *trailing] (None in trailing = any)."""
  if not isinstance(x, np.ndarray) and not hasattr(x, "__array__"):
    _fail(name, field, f"expected an array, got {type(x).__name__}")
  x = np.asarray(x)
  if x.dtype != dtype:
    _fail(name, field, f"expected dtype {np.dtype(dtype).name}, got {x.dtype.name}")
  want = (T,) + tuple(trailing)
  if x.ndim != len(want) or any(w is not None and w != s for w, s in zip(want, x.shape)):
    shown = ", ".join("?" if w is None else str(w) for w in want)
    _fail(name, field, f"expected shape [{shown}], got {list(x.shape)}")
  return x


def _check_finite(name, field, x) -> None:
  bad = ~np.isfinite(x)
  if bad.any():
    step = int(np.argwhere(bad)[0][0])
    _fail(name, field, f"expected finite values, got {x[step].tolist() if x.ndim > 1 else x[step]}", step)


def _check_quats(name, field, q, tol) -> None:
  err = np.abs(np.linalg.norm(q.astype(np.float64), axis=-1) - 1.0)
  if (err > tol).any():
    step = int(np.argmax(err > tol))
    _fail(name, field, f"expected a unit quaternion (| |q| - 1 | <= {tol}), got |q| = "
          f"{np.linalg.norm(q[step].astype(np.float64)):.6f} (normalize_quaternions() re-normalises "
          "explicitly)", step)


def _check_unit_interval(name, field, g) -> None:
  bad = (g < 0) | (g > 1)
  if bad.any():
    step = int(np.argmax(bad))
    _fail(name, field, f"expected a gripper opening in [0, 1], got {float(g[step])}", step)


def validate_episode(ep: Episode, *, name: str | None = None, min_length: int | None = None,
                     quat_tol: float = QUAT_TOL) -> Episode:
  """Checks one episode against the contract above; returns it unchanged.

  Raises ValueError naming the episode (`name`), the field, the step and what was expected, for:
  a missing or unknown key, a wrong dtype or shape, T disagreeing between fields, T < max(1,
  min_length), NaN/inf, a non-unit quaternion (in pose or action), a gripper value outside [0, 1],
  an unknown source, non-string task, a camera that geometry.camera_from_dict rejects or whose
  size differs from the images, a non-rigid hand_eye, or meta that is not JSON-able.
  """
  if not isinstance(ep, dict):
    raise ValueError(f"{_where(name)}: expected a dict, got {type(ep).__name__}")
  missing = [k for k in REQUIRED if k not in ep]
  if missing:
    _fail(name, missing[0], f"missing (an episode needs {list(REQUIRED)}, has {sorted(ep)})")
  unknown = sorted(set(ep) - set(REQUIRED) - set(OPTIONAL))
  if unknown:
    _fail(name, unknown[0], f"unknown key (allowed: {list(REQUIRED + OPTIONAL)})")

  image = np.asarray(ep["image"]) if hasattr(ep["image"], "__array__") else ep["image"]
  if not isinstance(image, np.ndarray) or image.ndim != 4 or image.shape[-1] != 3:
    _fail(name, "image", f"expected uint8 [T, H, W, 3], got {getattr(image, 'shape', type(image).__name__)}")
  T = image.shape[0]
  need = max(1, min_length or 0)
  if T < need:
    _fail(name, "image", f"expected at least {need} steps, got T = {T}")
  _check_array(name, "image", image, np.uint8, image.shape[1:], T)
  pose = _check_array(name, "pose", ep["pose"], np.float32, (7,), T)
  grip = _check_array(name, "gripper", ep["gripper"], np.float32, (), T)
  action = _check_array(name, "action", ep["action"], np.float32, (8,), T)
  for field, x in (("pose", pose), ("gripper", grip), ("action", action)):
    _check_finite(name, field, x)
  _check_quats(name, "pose", pose[:, 3:7], quat_tol)
  _check_quats(name, "action", action[:, 3:7], quat_tol)
  _check_unit_interval(name, "gripper", grip)
  _check_unit_interval(name, "action", action[:, 7])

  if not isinstance(ep["task"], str):
    _fail(name, "task", f"expected a str, got {type(ep['task']).__name__}")
  if ep["source"] not in SOURCES:
    _fail(name, "source", f"expected one of {SOURCES}, got {ep['source']!r}")
  he = np.asarray(ep["hand_eye"])
  if he.shape != (4, 4) or he.dtype != np.float32:
    _fail(name, "hand_eye", f"expected float32 [4, 4], got {he.dtype.name} {list(he.shape)}")
  R = he[:3, :3].astype(np.float64)
  if (not np.isfinite(he).all() or np.abs(he[3] - [0, 0, 0, 1]).max() > 1e-6
      or np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0):
    _fail(name, "hand_eye", f"expected a rigid transform (orthonormal R, det +1, last row 0 0 0 1), got {he.tolist()}")
  _check_camera(name, ep["camera"], image.shape[1], image.shape[2])

  if "sim_state" in ep:
    ss = ep["sim_state"]
    if not isinstance(ss, dict):
      _fail(name, "sim_state", f"expected a dict of arrays, got {type(ss).__name__}")
    for k, v in ss.items():
      v = np.asarray(v)
      if v.dtype.kind not in "fiub":
        _fail(name, f"sim_state.{k}", f"expected a numeric array, got dtype {v.dtype}")
      if v.ndim < 1 or v.shape[0] != T:
        _fail(name, f"sim_state.{k}", f"expected a leading time axis of length {T}, got shape {list(v.shape)}")
      if v.dtype.kind == "f":
        _check_finite(name, f"sim_state.{k}", v.reshape(T, -1))
  if "reward" in ep:
    _check_finite(name, "reward", _check_array(name, "reward", ep["reward"], np.float32, (), T))
  if "meta" in ep:
    if not isinstance(ep["meta"], dict):
      _fail(name, "meta", f"expected a JSON-able dict, got {type(ep['meta']).__name__}")
    try:
      json.dumps(ep["meta"], allow_nan=False)
    except (TypeError, ValueError) as e:
      _fail(name, "meta", f"expected a JSON-able dict: {e}")
  return ep


def _check_camera(name, cam, height, width) -> None:
  if not isinstance(cam, dict):
    _fail(name, "camera", f"expected geometry.camera_to_dict(...), got {type(cam).__name__}")
  try:
    c = geometry.camera_from_dict(cam)
  except (ValueError, TypeError) as e:
    _fail(name, "camera", str(e))
  if (c.height, c.width) != (height, width):
    _fail(name, "camera", f"expected the image size {height}x{width}, got {c.height}x{c.width} "
          "(use camera.resize)")


def shared_camera(episodes):
  """The (Camera, hand_eye [4,4]) all episodes share; ValueError naming the first that differs."""
  cam0, he0 = episodes[0]["camera"], np.asarray(episodes[0]["hand_eye"], np.float32)
  for i, ep in enumerate(episodes[1:], 1):
    if ep["camera"] != cam0 or not np.allclose(np.asarray(ep["hand_eye"]), he0, atol=1e-6):
      raise ValueError(f"episode {i} has another camera/hand_eye than episode 0; the world model assumes one "
                       f"camera per dataset")
  return geometry.camera_from_dict(cam0), he0


def normalize_quaternions(ep: Episode) -> Episode:
  """A copy of `ep` with the pose and action quaternions divided by their norm (explicit, never
  done by validation). Zero quaternions raise ValueError."""
  out = dict(ep)
  for field in ("pose", "action"):
    x = np.array(ep[field], np.float32, copy=True)
    n = np.linalg.norm(x[:, 3:7].astype(np.float64), axis=-1, keepdims=True)
    if (n < 1e-8).any():
      _fail(None, field, "cannot normalise a zero quaternion", int(np.argmax(n[:, 0] < 1e-8)))
    x[:, 3:7] = (x[:, 3:7] / n).astype(np.float32)
    out[field] = x
  return out


def episodes_equal(a: Episode, b: Episode) -> bool:
  """Bit-exact equality of two episodes (arrays, dtypes, metadata)."""
  if set(a) != set(b):
    return False
  for k in a:
    x, y = a[k], b[k]
    if k == "sim_state":
      if set(x) != set(y) or any(np.asarray(x[s]).dtype != np.asarray(y[s]).dtype
                                 or not np.array_equal(x[s], y[s]) for s in x):
        return False
    elif isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
      x, y = np.asarray(x), np.asarray(y)
      if x.dtype != y.dtype or x.shape != y.shape or x.tobytes() != y.tobytes():
        return False
    elif x != y:
      return False
  return True
