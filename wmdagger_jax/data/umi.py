"""UMI (universal manipulation interface) replay buffers -> episodes -> RLDS (extra `umi`).

A UMI `dataset.zarr.zip` is a zarr v2 zip store (docs/data_formats.md):
  meta/episode_ends             int64 [E]   exclusive end step of each episode
  data/camera{k}_rgb            uint8 [T, H, W, 3]  one frame per chunk, JPEG-XL
  data/robot{k}_eef_pos         f32 [T, 3]  TCP position, metres
  data/robot{k}_eef_rot_axis_angle f32 [T, 3]  TCP rotation vector, radians
  data/robot{k}_gripper_width   f32 [T, 1]  metres

Episodes get pose = [pos, quat(rot)], gripper = width / max_gripper_width (default: the largest
width in the file; values in [-tol, 0) are clipped to 0, lower ones are an error), and
action[t] = [pose, gripper] at t+1 (the last step holds its pose). The camera is the GoPro fisheye
of UMI's intrinsics JSON, cropped and resized as UMI's get_image_transform does (centre crop of
the full-resolution frame to the output aspect ratio, then resize).
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

from wmdagger_jax import geometry
from wmdagger_jax.data.episodes import Episode, validate_episode

# EE(TCP)-from-camera of UMI's gripper: scripts_slam_pipeline/06_generate_dataset_plan.py puts the
# TCP at (0, cam_to_center_height=0.086, cam_to_mount_offset 0.01465 + tcp_offset 0.205) metres in
# the GoPro's OpenCV frame, no rotation; hand_eye is the inverse of that transform.
UMI_HAND_EYE = np.array([[1, 0, 0, 0], [0, 1, 0, -0.086], [0, 0, 1, -0.21965], [0, 0, 0, 1]], np.float32)


def umi_camera(intrinsics: dict | str, height: int, width: int, *, crop_ratio: float = 1.0) -> geometry.Camera:
  """The fisheye camera of frames of height x width made from a full-resolution UMI intrinsics JSON
  ({"intrinsic_type": "FISHEYE", "image_height", "image_width", "intrinsics": {focal_length,
  principal_pt_x, principal_pt_y, radial_distortion_1..4}}), as UMI's parse_fisheye_intrinsics
  (fx = fy = focal_length) and get_image_transform(in_res, out_res, crop_ratio) define it."""
  if isinstance(intrinsics, str):
    if not os.path.exists(intrinsics):
      raise FileNotFoundError(f"UMI intrinsics file {intrinsics!r} does not exist")
    with open(intrinsics) as f:
      intrinsics = json.load(f)
  if intrinsics.get("intrinsic_type") != "FISHEYE":
    raise ValueError(f"UMI intrinsics: intrinsic_type must be 'FISHEYE', got {intrinsics.get('intrinsic_type')!r}")
  try:
    ih, iw = int(intrinsics["image_height"]), int(intrinsics["image_width"])
    it = intrinsics["intrinsics"]
    f, px, py = float(it["focal_length"]), float(it["principal_pt_x"]), float(it["principal_pt_y"])
    dist = np.array([float(it[f"radial_distortion_{i}"]) for i in range(1, 5)], np.float32)
  except KeyError as e:
    raise ValueError(f"UMI intrinsics: missing field {e}") from None
  ch = round(ih * crop_ratio)
  cw = round(ih * crop_ratio / height * width)
  if cw > iw:
    raise ValueError(f"UMI intrinsics: a {width}x{height} output needs a {cw} px wide crop of {iw} px frames")
  w0, h0 = (iw - cw) // 2, (ih - ch) // 2
  sx, sy = width / cw, height / ch
  K = np.array([[f * sx, 0, (px - w0) * sx], [0, f * sy, (py - h0) * sy], [0, 0, 1]], np.float32)
  return geometry.fisheye(K, dist, height, width)


def _open(zip_path: str):
  import imagecodecs.numcodecs
  import zarr
  if not os.path.exists(zip_path):
    raise FileNotFoundError(f"UMI replay buffer {zip_path!r} does not exist")
  imagecodecs.numcodecs.register_codecs()
  store = zarr.storage.ZipStore(zip_path, mode="r")
  try:
    return store, zarr.open_group(store=store, mode="r")
  except Exception as e:
    store.close()
    raise ValueError(f"{zip_path}: not a zarr replay buffer ({type(e).__name__}: {e})") from None


def _get(root, key: str, zip_path: str):
  try:
    return root[key]
  except KeyError:
    have = sorted(f"data/{k}" for k in root["data"].keys()) if "data" in root else []
    raise ValueError(f"{zip_path}: missing array {key!r} (has {have} and meta/episode_ends?)") from None


def read_umi(zip_path: str, intrinsics: dict | str, *, camera_index: int = 0, robot_index: int = 0,
             max_gripper_width: float | None = None, gripper_tol: float = 0.05, task: str = "umi",
             source: str = "expert", hand_eye: np.ndarray = UMI_HAND_EYE, crop_ratio: float = 1.0,
             min_length: int | None = None) -> list[Episode]:
  """Reads a UMI replay buffer into validated episodes (see the module docstring)."""
  store, root = _open(zip_path)
  try:
    ends = np.asarray(_get(root, "meta/episode_ends", zip_path)[:], np.int64)
    img = _get(root, f"data/camera{camera_index}_rgb", zip_path)
    pos = np.asarray(_get(root, f"data/robot{robot_index}_eef_pos", zip_path)[:])
    rot = np.asarray(_get(root, f"data/robot{robot_index}_eef_rot_axis_angle", zip_path)[:])
    width = np.asarray(_get(root, f"data/robot{robot_index}_gripper_width", zip_path)[:]).reshape(-1)
    T = img.shape[0]
    for name, x, shape in (("eef_pos", pos, (T, 3)), ("eef_rot_axis_angle", rot, (T, 3)), ("gripper_width", width, (T,))):
      if x.shape != shape:
        raise ValueError(f"{zip_path}: data/robot{robot_index}_{name} has shape {list(x.shape)}, expected "
                         f"{list(shape)} (T = {T} frames in camera{camera_index}_rgb)")
    if img.dtype != np.uint8 or img.ndim != 4 or img.shape[-1] != 3:
      raise ValueError(f"{zip_path}: camera{camera_index}_rgb must be uint8 [T, H, W, 3], got {img.dtype} {list(img.shape)}")
    if len(ends) == 0 or np.any(np.diff(ends) <= 0) or ends[0] <= 0 or ends[-1] != T:
      raise ValueError(f"{zip_path}: meta/episode_ends must increase strictly from > 0 to T = {T}, got {ends.tolist()}")
    if not (np.isfinite(pos).all() and np.isfinite(rot).all() and np.isfinite(width).all()):
      raise ValueError(f"{zip_path}: NaN/inf in robot{robot_index} poses or gripper widths")
    wmax = float(width.max()) if max_gripper_width is None else float(max_gripper_width)
    if wmax <= 0:
      raise ValueError(f"max_gripper_width must be > 0, got {wmax}")
    g = width / wmax
    bad = (g < -gripper_tol) | (g > 1 + gripper_tol)
    if bad.any():
      s = int(np.argmax(bad))
      raise ValueError(f"{zip_path}: robot{robot_index}_gripper_width at step {s} is {width[s]} m, outside "
                       f"[0, max_gripper_width = {wmax}] beyond the tolerance {gripper_tol}")
    g = np.clip(g, 0.0, 1.0).astype(np.float32)
    quat = np.asarray(geometry.axis_angle_to_quat(rot.astype(np.float32)), np.float32)
    pose = np.concatenate([pos.astype(np.float32), quat], -1)
    H, W = img.shape[1:3]
    camera = geometry.camera_to_dict(umi_camera(intrinsics, H, W, crop_ratio=crop_ratio))
    episodes, start = [], 0
    for e, end in enumerate(ends):
      p, gg = pose[start:end], g[start:end]
      nxt = np.concatenate([np.arange(1, len(p)), [len(p) - 1]])
      ep = {"image": np.asarray(img[start:end]), "pose": p, "gripper": gg,
            "action": np.concatenate([p[nxt], gg[nxt, None]], -1).astype(np.float32),
            "task": task, "source": source, "camera": camera, "hand_eye": np.asarray(hand_eye, np.float32),
            "meta": {"umi_episode": e, "umi_file": os.path.basename(zip_path), "max_gripper_width": wmax}}
      episodes.append(validate_episode(ep, name=f"{zip_path}[{e}]", min_length=min_length))
      start = int(end)
    return episodes
  finally:
    store.close()


def import_umi(zip_path: str, intrinsics: dict | str, out_path: str, **kw: Any) -> str:
  """read_umi(zip_path, intrinsics, **kw) written as a new RLDS dataset at out_path; returns the round dir."""
  from wmdagger_jax.data import rlds
  return rlds.write_episodes(out_path, read_umi(zip_path, intrinsics, **kw))
