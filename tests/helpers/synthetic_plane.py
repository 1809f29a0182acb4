"""A real action-conditioned video without the simulator: an eye-in-hand camera looking down at a
textured table plane (z = 0), moved by a smooth random walk of end-effector poses (translation in x, y,
z and yaw). Each frame is ray-cast exactly with geometry.pixel_rays: ray from the camera centre,
intersected with the plane, coloured by the texture (tiles of random colour, wrapped every metre).

Episodes follow the data contract: pose[t] is the EE pose at frame t, action[t] = pose[t+1] (the
commanded target following observation t, perfectly tracked), gripper/action[..., 7] open = 1.
"""

from __future__ import annotations

import numpy as np

from wmdagger_jax import geometry

TILES = 8  # tiles per metre


def make_texture(seed: int = 0, tiles: int = TILES) -> np.ndarray:
  """float32 [tiles, tiles, 3] random tile colours in [0, 1]."""
  return np.random.default_rng(seed).uniform(0.05, 0.95, (tiles, tiles, 3)).astype(np.float32)


def make_camera(size: int, fovy_deg: float = 75.0):
  f = 0.5 * size / np.tan(np.deg2rad(fovy_deg) / 2)
  K = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]], np.float32)
  return geometry.pinhole(K, size, size)


DOWN = np.array([0.0, 1.0, 0.0, 0.0], np.float32)  # EE rotated 180 deg about x: its z axis points down


def render(poses: np.ndarray, camera, hand_eye: np.ndarray, texture: np.ndarray) -> np.ndarray:
  """poses [T, 7] (t, q wxyz) -> uint8 [T, H, W, 3]."""
  rays = np.asarray(geometry.pixel_rays(camera))  # [H, W, 3] camera frame
  T_cam = np.asarray(geometry.camera_pose(geometry.pose_to_matrix(poses[:, :3], poses[:, 3:7]), hand_eye))
  d = np.einsum("tij,hwj->thwi", T_cam[:, :3, :3], rays)
  o = T_cam[:, None, None, :3, 3]
  s = -o[..., 2] / np.minimum(d[..., 2], -1e-3)
  hit = o[..., :2] + s[..., None] * d[..., :2]  # [T, H, W, 2] metres on the plane
  n = texture.shape[0]
  ij = np.floor(hit * n).astype(np.int64) % n
  img = texture[ij[..., 1], ij[..., 0]]
  return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


def random_walk(rng: np.random.Generator, steps: int, speed: float = 0.015, yaw_speed_deg: float = 2.0):
  """EE poses [steps, 7]: smooth random velocity (AR(1)) in x, y, small z, and yaw."""
  pos = np.array([rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.25, 0.35)])
  yaw = rng.uniform(-np.pi, np.pi)
  vel, yaw_rate = np.zeros(3), 0.0
  out = []
  for _ in range(steps):
    vel = 0.8 * vel + 0.2 * rng.normal(0, 1, 3) * np.array([speed, speed, 0.3 * speed]) * 2.2
    yaw_rate = 0.8 * yaw_rate + 0.2 * rng.normal(0, np.deg2rad(yaw_speed_deg)) * 2.2
    pos = pos + vel
    pos[2] = np.clip(pos[2], 0.2, 0.4)
    yaw += yaw_rate
    q_yaw = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
    q = np.asarray(geometry.quat_multiply(q_yaw, DOWN))
    out.append(np.concatenate([pos, q]))
  return np.asarray(out, np.float32)


def make_episodes(num: int, steps: int, size: int = 32, seed: int = 0, source: str = "play", *,
                  speed: float = 0.015, tiles: int = TILES):
  """num episodes of `steps` frames, images uint8 [steps, size, size, 3]; speed: metres per step (scale
  of the random walk), tiles: texture tiles per metre."""
  rng = np.random.default_rng(seed)
  camera = make_camera(size)
  hand_eye = np.eye(4, dtype=np.float32)
  texture = make_texture(0, tiles)
  eps = []
  for _ in range(num):
    poses = random_walk(rng, steps + 1, speed=speed)
    actions = np.concatenate([poses[1:], np.ones((steps, 1), np.float32)], axis=1)
    eps.append({"image": render(poses[:steps], camera, hand_eye, texture), "pose": poses[:steps],
                "gripper": np.ones(steps, np.float32), "action": actions.astype(np.float32), "task": "plane",
                "source": source, "camera": geometry.camera_to_dict(camera), "hand_eye": hand_eye})
  return eps
