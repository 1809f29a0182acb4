"""Geometry of the eye-in-hand camera: quaternions, rigid transforms, camera models, pixel rays and
the paper's Action2Image condition. Pure functions, jit-able and vmappable.

Conventions (docs/DESIGN.md):
  * Quaternions are (w, x, y, z), unit norm, Hamilton product, as MuJoCo.
  * A pose is (t [3] metres, q [4]) in the world frame; a 4x4 transform maps local -> world.
  * An action is [t(3), q(4), g(1)]: the commanded end-effector pose and gripper opening in [0, 1].
  * Cameras use OpenCV's frame: x right, y down, z forward. Pixel (u, v) is the square
    [u, u+1) x [v, v+1); its ray goes through the centre (u + 0.5, v + 0.5).
  * `hand_eye` is the 4x4 end-effector-from-camera transform: camera pose = EE pose @ hand_eye.

Eager calls check their inputs (shapes, NaN, unit quaternions) and raise ValueError naming the
argument. Under `jax.jit` the values are tracers and are not checked: jitted callers are assumed to
pass unit quaternions and finite actions (validate data once, at load time).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

QUAT_TOL = 1e-3  # accepted | |q| - 1 | for a "unit" quaternion


# ----------------------------------------------------------------------------------------------------
# Input checks (eager only)


def _concrete(x) -> bool:
  return not isinstance(x, jax.core.Tracer)


def _check_shape(name: str, x, last: tuple[int, ...], ndim: int | None = None) -> None:
  shape = tuple(np.shape(x))
  if shape[len(shape) - len(last):] != last or len(shape) < len(last):
    raise ValueError(f"{name} must have shape [..., {', '.join(map(str, last))}], got {shape}")
  if ndim is not None and len(shape) != ndim:
    raise ValueError(f"{name} must have {ndim} dimensions, got shape {shape}")


def _check_finite(name: str, x) -> None:
  if _concrete(x):
    arr = np.asarray(x)
    if not np.all(np.isfinite(arr)):
      idx = np.argwhere(~np.isfinite(arr))[0]
      raise ValueError(f"{name} contains NaN or inf (first at index {tuple(int(i) for i in idx)})")


def check_unit_quaternion(q, name: str = "q", tol: float = QUAT_TOL) -> None:
  """Raises ValueError if a concrete `q [..., 4]` is not unit within `tol` (no-op under jit)."""
  _check_shape(name, q, (4,))
  if _concrete(q):
    _check_finite(name, q)
    norms = np.linalg.norm(np.asarray(q, np.float64), axis=-1)
    bad = np.abs(norms - 1.0) > tol
    if np.any(bad):
      idx = tuple(int(i) for i in np.argwhere(bad)[0]) if norms.ndim else ()
      raise ValueError(f"{name} must be a unit quaternion (w, x, y, z) within {tol}: |q| = "
                       f"{float(norms[idx] if norms.ndim else norms):.6f} at index {idx}. "
                       f"Normalise it explicitly with geometry.quat_normalize if that is intended.")


def check_actions(actions, name: str = "actions") -> None:
  """Raises ValueError if concrete `actions [..., 8]` have the wrong shape, NaN, a non-unit quaternion
  or a gripper value outside [0, 1]."""
  _check_shape(name, actions, (8,))
  if _concrete(actions):
    _check_finite(name, actions)
    check_unit_quaternion(np.asarray(actions)[..., 3:7], f"{name}[..., 3:7] (quaternion)")
    g = np.asarray(actions)[..., 7]
    if np.any((g < -1e-6) | (g > 1 + 1e-6)):
      raise ValueError(f"{name}[..., 7] (gripper) must be in [0, 1], got range [{g.min():.4g}, {g.max():.4g}]")


# ----------------------------------------------------------------------------------------------------
# Quaternions (w, x, y, z)


def quat_normalize(q: jax.Array) -> jax.Array:
  """q / |q|  # [..., 4]"""
  return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def quat_conjugate(q: jax.Array) -> jax.Array:
  return q * jnp.array([1.0, -1.0, -1.0, -1.0], q.dtype)


def quat_multiply(a: jax.Array, b: jax.Array) -> jax.Array:
  """Hamilton product a ⊗ b  # [..., 4] (rotation b first, then a)."""
  aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
  bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
  return jnp.stack([
      aw * bw - ax * bx - ay * by - az * bz,
      aw * bx + ax * bw + ay * bz - az * by,
      aw * by - ax * bz + ay * bw + az * bx,
      aw * bz + ax * by - ay * bx + az * bw,
  ], axis=-1)


def quat_rotate(q: jax.Array, v: jax.Array) -> jax.Array:
  """Rotates vectors v [..., 3] by unit quaternions q [..., 4]."""
  w, u = q[..., :1], q[..., 1:]
  t = 2.0 * jnp.cross(u, v)
  return v + w * t + jnp.cross(u, t)


def quat_to_matrix(q: jax.Array) -> jax.Array:
  """Unit quaternion [..., 4] -> rotation matrix [..., 3, 3]."""
  w, x, y, z = jnp.moveaxis(q, -1, 0)
  return jnp.stack([
      jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
      jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
      jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
  ], axis=-2)


def matrix_to_quat(R: jax.Array) -> jax.Array:
  """Rotation matrix [..., 3, 3] -> unit quaternion [..., 4] with w >= 0 (Shepperd's method)."""
  m = R
  tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
  # Four candidates, each well conditioned when its leading component is the largest.
  cands = jnp.stack([
      jnp.stack([1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
      jnp.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                 m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
      jnp.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0],
                 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1]], -1),
      jnp.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1),
  ], axis=-2)  # [..., 4 candidates, 4]
  lead = jnp.stack([1 + tr, 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                    1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1)
  best = jnp.argmax(lead, axis=-1)
  q = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
  q = quat_normalize(q)
  return jnp.where(q[..., :1] < 0, -q, q)


def axis_angle_to_quat(aa: jax.Array) -> jax.Array:
  """Rotation vector [..., 3] (axis * angle, radians) -> unit quaternion [..., 4]."""
  theta = jnp.linalg.norm(aa, axis=-1, keepdims=True)
  small = theta < 1e-8
  safe = jnp.where(small, 1.0, theta)
  scale = jnp.where(small, 0.5 - theta ** 2 / 48.0, jnp.sin(safe / 2) / safe)
  return jnp.concatenate([jnp.cos(theta / 2), aa * scale], axis=-1)


def quat_to_axis_angle(q: jax.Array) -> jax.Array:
  """Unit quaternion [..., 4] -> rotation vector [..., 3] with angle in [0, pi]."""
  q = jnp.where(q[..., :1] < 0, -q, q)
  w, v = q[..., :1], q[..., 1:]
  s = jnp.linalg.norm(v, axis=-1, keepdims=True)
  theta = 2.0 * jnp.arctan2(s, w)
  small = s < 1e-8
  scale = jnp.where(small, 2.0 / jnp.where(small, w, 1.0), theta / jnp.where(small, 1.0, s))
  return v * scale


def matrix_to_rot6d(R: jax.Array) -> jax.Array:
  """Rotation [..., 3, 3] -> 6D representation [..., 6]: its first two columns (Zhou et al. 2019)."""
  return jnp.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def rot6d_to_matrix(x: jax.Array) -> jax.Array:
  """6D representation [..., 6] -> rotation [..., 3, 3] by Gram-Schmidt."""
  a, b = x[..., :3], x[..., 3:]
  c0 = a / jnp.linalg.norm(a, axis=-1, keepdims=True)
  b = b - jnp.sum(c0 * b, axis=-1, keepdims=True) * c0
  c1 = b / jnp.linalg.norm(b, axis=-1, keepdims=True)
  return jnp.stack([c0, c1, jnp.cross(c0, c1)], axis=-1)


# ----------------------------------------------------------------------------------------------------
# Rigid transforms


def pose_to_matrix(t: jax.Array, q: jax.Array) -> jax.Array:
  """(t [..., 3], q [..., 4]) -> 4x4 transform [..., 4, 4]."""
  if _concrete(q):
    check_unit_quaternion(q, "q")
  R = quat_to_matrix(q)
  top = jnp.concatenate([R, t[..., :, None]], axis=-1)
  bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], top.dtype), top.shape[:-2] + (1, 4))
  return jnp.concatenate([top, bottom], axis=-2)


def matrix_to_pose(T: jax.Array) -> tuple[jax.Array, jax.Array]:
  """4x4 transform [..., 4, 4] -> (t [..., 3], q [..., 4], w >= 0)."""
  return T[..., :3, 3], matrix_to_quat(T[..., :3, :3])


def action_to_matrix(action: jax.Array) -> jax.Array:
  """Action [..., 8] = [t, q, g] -> end-effector transform [..., 4, 4] (gripper dropped)."""
  return pose_to_matrix(action[..., :3], action[..., 3:7])


def invert_transform(T: jax.Array) -> jax.Array:
  """Inverse of rigid transforms [..., 4, 4]."""
  R, t = T[..., :3, :3], T[..., :3, 3]
  Rt = jnp.swapaxes(R, -1, -2)
  top = jnp.concatenate([Rt, -(Rt @ t[..., None])], axis=-1)
  return jnp.concatenate([top, T[..., 3:, :]], axis=-2)


def camera_pose(ee_T: jax.Array, hand_eye: jax.Array) -> jax.Array:
  """World-from-camera [..., 4, 4] = world-from-EE [..., 4, 4] @ EE-from-camera (hand_eye [4, 4])."""
  return ee_T @ hand_eye


# ----------------------------------------------------------------------------------------------------
# Cameras


@struct.dataclass
class Camera:
  """A camera model as a pytree: intrinsics K [3, 3] and distortion [4] are arrays; the model name
  ("pinhole" or "fisheye", Kannala-Brandt as cv2.fisheye) and the image size are static."""

  K: jax.Array
  dist: jax.Array
  model: str = struct.field(pytree_node=False, default="pinhole")
  height: int = struct.field(pytree_node=False, default=0)
  width: int = struct.field(pytree_node=False, default=0)

  def resize(self, height: int, width: int) -> "Camera":
    """The same camera at another resolution (e.g. the latent grid): K scaled per axis."""
    if height <= 0 or width <= 0:
      raise ValueError(f"resize needs a positive size, got ({height}, {width})")
    s = jnp.array([[width / self.width, 0, 0], [0, height / self.height, 0], [0, 0, 1]], jnp.float32)
    return Camera(K=s @ self.K, dist=self.dist, model=self.model, height=int(height), width=int(width))


def _check_camera_args(K, height: int, width: int) -> None:
  if np.shape(K) != (3, 3):
    raise ValueError(f"K must be a 3x3 intrinsics matrix, got shape {np.shape(K)}")
  _check_finite("K", K)
  if not (isinstance(height, (int, np.integer)) and isinstance(width, (int, np.integer))
          and height > 0 and width > 0):
    raise ValueError(f"height and width must be positive integers, got ({height!r}, {width!r})")
  if _concrete(K):
    k = np.asarray(K)
    if k[0, 0] <= 0 or k[1, 1] <= 0 or abs(k[2, 2] - 1) > 1e-6 or np.any(k[1:, 0] != 0) or np.any(k[2, :2] != 0):
      raise ValueError(f"K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {k.tolist()}")


def pinhole(K, height: int, width: int) -> Camera:
  """A pinhole camera with intrinsics K [3, 3] (pixels) for images of height x width."""
  _check_camera_args(K, height, width)
  return Camera(K=jnp.asarray(K, jnp.float32), dist=jnp.zeros(4, jnp.float32), model="pinhole",
                height=int(height), width=int(width))


def fisheye(K, dist_coeffs, height: int, width: int) -> Camera:
  """A Kannala-Brandt fisheye camera (cv2.fisheye's model, UMI's GoPro): K [3, 3] and the four
  coefficients (k1, k2, k3, k4) of theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)."""
  _check_camera_args(K, height, width)
  if np.shape(dist_coeffs) not in ((4,), (4, 1), (1, 4)):
    raise ValueError(f"dist_coeffs must hold the 4 Kannala-Brandt coefficients, got shape {np.shape(dist_coeffs)}")
  _check_finite("dist_coeffs", dist_coeffs)
  return Camera(K=jnp.asarray(K, jnp.float32), dist=jnp.asarray(dist_coeffs, jnp.float32).reshape(4),
                model="fisheye", height=int(height), width=int(width))


def camera_to_dict(cam: Camera) -> dict[str, Any]:
  """JSON-able description of a camera (stored in episode metadata)."""
  return {"model": cam.model, "K": np.asarray(cam.K, np.float64).tolist(),
          "dist": np.asarray(cam.dist, np.float64).tolist(), "height": cam.height, "width": cam.width}


def camera_from_dict(d: dict[str, Any]) -> Camera:
  """Inverse of camera_to_dict; raises ValueError naming a missing or wrong field."""
  for key in ("model", "K", "height", "width"):
    if key not in d:
      raise ValueError(f"camera description lacks {key!r} (has {sorted(d)})")
  if d["model"] == "pinhole":
    return pinhole(np.asarray(d["K"], np.float32), int(d["height"]), int(d["width"]))
  if d["model"] == "fisheye":
    if "dist" not in d:
      raise ValueError("fisheye camera description lacks 'dist' (4 Kannala-Brandt coefficients)")
    return fisheye(np.asarray(d["K"], np.float32), np.asarray(d["dist"], np.float32), int(d["height"]), int(d["width"]))
  raise ValueError(f"camera model must be 'pinhole' or 'fisheye', got {d['model']!r}")


def _fisheye_theta(theta_d: jax.Array, k: jax.Array, iters: int = 20) -> jax.Array:
  """Solves theta_d = theta (1 + k1 th^2 + k2 th^4 + k3 th^6 + k4 th^8) for theta by Newton's method."""
  def body(theta, _):
    t2 = theta * theta
    f = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))) - theta_d
    df = 1 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
    return jnp.clip(theta - f / df, 0.0, jnp.pi), None
  theta, _ = jax.lax.scan(body, theta_d, None, length=iters)
  return theta


def pixel_rays(camera: Camera) -> jax.Array:
  """Unit viewing rays through the pixel centres, camera frame (OpenCV)  # [H, W, 3]."""
  v, u = jnp.meshgrid(jnp.arange(camera.height, dtype=jnp.float32) + 0.5,
                      jnp.arange(camera.width, dtype=jnp.float32) + 0.5, indexing="ij")
  pix = jnp.stack([u, v, jnp.ones_like(u)], axis=-1)  # [H, W, 3]
  xn = pix @ jnp.linalg.inv(camera.K).T  # K^-1 [u, v, 1]
  if camera.model == "pinhole":
    return xn / jnp.linalg.norm(xn, axis=-1, keepdims=True)
  if camera.model != "fisheye":
    raise ValueError(f"unknown camera model {camera.model!r}")
  xd = xn[..., :2]
  theta_d = jnp.linalg.norm(xd, axis=-1)
  theta = _fisheye_theta(theta_d, camera.dist)
  scale = jnp.where(theta_d > 1e-12, jnp.sin(theta) / jnp.where(theta_d > 1e-12, theta_d, 1.0), 1.0)
  return jnp.concatenate([xd * scale[..., None], jnp.cos(theta)[..., None]], axis=-1)


def project(camera: Camera, points: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Pixel coordinates of camera-frame points, the inverse of `pixel_rays`  # ([..., 2], [...] bool).

  points [..., 3] (OpenCV camera frame) -> (uv [..., 2], valid [...]): uv in the convention of the module
  docstring (the centre of pixel (u, v) is (u + 0.5, v + 0.5), as cv2.projectPoints with K), valid where
  the point is in front of the camera (pinhole: z > 0; fisheye: any direction but straight behind). The
  fisheye model is cv2.fisheye's: theta = atan2(r, z), theta_d = theta (1 + k1 theta^2 + .. + k4 theta^8).
  Points outside the image get coordinates outside [0, W) x [0, H), not clipped."""
  x, y, z = points[..., 0], points[..., 1], points[..., 2]
  if camera.model == "pinhole":
    valid = z > 1e-9
    zs = jnp.where(valid, z, 1.0)
    xn = jnp.stack([x / zs, y / zs], axis=-1)
  elif camera.model == "fisheye":
    r = jnp.sqrt(x * x + y * y)
    theta = jnp.arctan2(r, z)
    valid = theta < jnp.pi - 1e-6
    t2, k = theta * theta, camera.dist
    theta_d = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
    scale = jnp.where(r > 1e-12, theta_d / jnp.where(r > 1e-12, r, 1.0), 1.0 / jnp.where(z > 0, z, 1.0))
    xn = jnp.stack([x, y], axis=-1) * scale[..., None]
  else:
    raise ValueError(f"unknown camera model {camera.model!r}")
  K = camera.K
  u = K[0, 0] * xn[..., 0] + K[0, 1] * xn[..., 1] + K[0, 2]
  v = K[1, 1] * xn[..., 1] + K[1, 2]
  return jnp.stack([u, v], axis=-1), valid


def plane_maps(camera: Camera, src_T: jax.Array, dst_T: jax.Array, plane_z: float = 0.0):
  """Where each pixel of the destination camera looks in the source camera, through the plane z = plane_z
  ([H, W, 2] float32, [H, W] bool).

  camera: both cameras' model; src_T, dst_T [4, 4]: world-from-camera (OpenCV axes) of the source and the
  destination. Returns the source pixel coordinates (`project`'s convention: the centre of pixel
  (u, v) is (u + 0.5, v + 0.5)) and valid, False where the ray misses the plane ahead of the camera or the
  plane point is not in front of the source. Pure: jit and vmap over the transforms."""
  rays = pixel_rays(camera)  # [H, W, 3], destination camera frame
  d = rays @ dst_T[:3, :3].T  # world directions
  o = dst_T[:3, 3]
  dz = d[..., 2]
  hit = jnp.abs(dz) > 1e-9
  s = (plane_z - o[2]) / jnp.where(hit, dz, 1.0)
  hit = hit & (s > 0)
  points = o + s[..., None] * d  # [H, W, 3] on the plane
  in_src = (points - src_T[:3, 3]) @ src_T[:3, :3]  # R^T (X - t), row vectors
  uv, valid = project(camera, in_src)
  return uv.astype(jnp.float32), hit & valid


# ----------------------------------------------------------------------------------------------------
# Action2Image


RAY_SHIFTS = ("unit", "raw")


def action2image(anchor_action: jax.Array, actions: jax.Array, camera: Camera, hand_eye: jax.Array, *,
                 kind: str = "action2image", frame: str = "world", shift: str = "unit",
                 height: int | None = None, width: int | None = None, eps: float = 1e-6) -> jax.Array:
  """The paper's dense geometric condition C_geo of actions relative to an anchor  # [T, H, W, 7].

  anchor_action [8]: the action (commanded EE pose) of the reference frame t (the last context frame).
  actions [T, 8]: the actions a_{t+i}. camera: pinhole or fisheye; height/width: compute at another
  resolution (the world model asks for its latent grid). hand_eye [4, 4]: EE-from-camera.

  kind="action2image": [ΔO, ΔD, g] with ΔO = o_{t+i} - o_t broadcast over pixels, ΔD the
    per-pixel direction shift d_{t+i} - d_t, g the gripper opening g_{t+i} broadcast.
    shift="unit" (the paper) normalises ΔD to unit length, (d_{t+i} - d_t) / |d_{t+i} - d_t| (0 where
    |shift| <= eps, e.g. pure translation): it keeps where each ray turns, not by how much, so every
    rotation however small gives unit vectors and a pure translation exactly 0. shift="raw" keeps
    d_{t+i} - d_t as it is (|ΔD| = 2 sin(angle / 2) of the ray's turn): continuous in the motion, 0 for
    a pure translation and small for a small rotation. Ignored for kind="plucker".
  kind="plucker": [o × d, d, g] of each pixel's ray, with the origin o = o_{t+i} - o_t.
  frame="world" (the paper) expresses the vectors in the world frame; "anchor" in the anchor
  camera's frame (invariant to where in the world the anchor is).
  """
  if kind not in ("action2image", "plucker"):
    raise ValueError(f"kind must be 'action2image' or 'plucker', got {kind!r}")
  if frame not in ("world", "anchor"):
    raise ValueError(f"frame must be 'world' or 'anchor', got {frame!r}")
  if shift not in RAY_SHIFTS:
    raise ValueError(f"shift must be one of {RAY_SHIFTS}, got {shift!r}")
  _check_shape("anchor_action", anchor_action, (8,), ndim=1)
  _check_shape("actions", actions, (8,), ndim=2)
  _check_shape("hand_eye", hand_eye, (4, 4), ndim=2)
  check_actions(anchor_action, "anchor_action")
  check_actions(actions, "actions")
  _check_finite("hand_eye", hand_eye)
  if (height is None) != (width is None):
    raise ValueError("give both height and width, or neither")
  cam = camera if height is None else camera.resize(height, width)
  rays = pixel_rays(cam)  # [H, W, 3]
  T_a = camera_pose(action_to_matrix(anchor_action), hand_eye)
  T = camera_pose(action_to_matrix(actions), hand_eye)  # [T, 4, 4]
  R_a, o_a = T_a[:3, :3], T_a[:3, 3]
  R, o = T[:, :3, :3], T[:, :3, 3]
  d_a = rays @ R_a.T  # [H, W, 3]
  d = jnp.einsum("tij,hwj->thwi", R, rays)  # [T, H, W, 3]
  d_o = o - o_a  # [T, 3]
  if frame == "anchor":  # world vectors -> anchor camera frame: R_a^T v
    d_a, d, d_o = rays, d @ R_a, d_o @ R_a
  n_t, h, w = actions.shape[0], cam.height, cam.width
  grip = jnp.broadcast_to(actions[:, None, None, 7:8], (n_t, h, w, 1))
  origin = jnp.broadcast_to(d_o[:, None, None, :], (n_t, h, w, 3))
  if kind == "plucker":
    return jnp.concatenate([jnp.cross(origin, d), d, grip], axis=-1)
  d_d = d - d_a[None]
  if shift == "unit":
    norm = jnp.linalg.norm(d_d, axis=-1, keepdims=True)
    d_d = jnp.where(norm > eps, d_d / jnp.where(norm > eps, norm, 1.0), 0.0)
  return jnp.concatenate([origin, d_d, grip], axis=-1)
