"""UMI (universal manipulation interface) replay buffers -> episodes -> RLDS (extra `umi`), streamed.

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
the full-resolution frame to the output aspect ratio, then resize). A rectified buffer (UMI's
07_generate_replay_buffer.py `--out_fov F`: frames remapped by FisheyeRectConverter) is read with
`out_fov=F`: a pinhole camera of vertical field of view F degrees, f = (H / 2) / tan(F / 2), principal
point (W / 2, H / 2), as that converter's out_K (the buffer does not record F).

Episodes are streamed (`iter_umi`): the low-dimensional arrays are read once, the frames of one
episode at a time, so memory stays at about one episode's frames (a real buffer is tens of GB per
camera). Before the first episode every chunk of every array read is checked to be in the zip: zarr
reads a missing chunk as the fill value (a black frame, a zero pose) without a word, so a missing
one is an error naming the array and its steps. A frame that does not decode (a truncated JPEG-XL
chunk) is an error naming the file, the array, the step and the chunk.
"""

from __future__ import annotations

import json
import math
import os
import zipfile
from typing import Any, Iterator

import numpy as np

from wmdagger_jax import geometry
from wmdagger_jax.data import rlds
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


def rectified_camera(out_fov: float, height: int, width: int) -> geometry.Camera:
  """The pinhole camera of a buffer written with UMI's `--out_fov out_fov` (degrees, vertical) at
  height x width: FisheyeRectConverter's out_K (f = (H / 2) / tan(fov / 2), centre (W / 2, H / 2))."""
  if not 0 < float(out_fov) < 180:
    raise ValueError(f"out_fov must be a vertical field of view in (0, 180) degrees, got {out_fov}")
  f = (height / 2) / math.tan(math.radians(float(out_fov)) / 2)
  return geometry.pinhole(np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], np.float32), height, width)


def _open(zip_path: str):
  import imagecodecs.numcodecs
  import zarr
  if not os.path.exists(zip_path):
    raise FileNotFoundError(f"UMI replay buffer {zip_path!r} does not exist")
  imagecodecs.numcodecs.register_codecs(verbose=False)  # quiet when already registered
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


def _array_meta(names: set[str], key: str) -> tuple[str, str] | None:
  """(zarr format "v2" | "v3", its metadata file in the zip) of the array `key`, or None."""
  if f"{key}/.zarray" in names:
    return "v2", f"{key}/.zarray"
  if f"{key}/zarr.json" in names:
    return "v3", f"{key}/zarr.json"
  return None


def missing_chunks(zip_path: str, key: str) -> list[tuple[int, int]]:
  """The step ranges [start, end) of the chunks of array `key` that the zip does not hold."""
  with zipfile.ZipFile(zip_path) as z:
    names = set(z.namelist())
    found = _array_meta(names, key)
    if found is None:
      return []
    fmt, meta_name = found
    meta = json.loads(z.read(meta_name))
  if fmt == "v2":
    shape, chunks = meta["shape"], meta["chunks"]
    sep = meta.get("dimension_separator") or "."
    name = lambda idx: f"{key}/" + sep.join(map(str, idx))
  else:
    shape, chunks = meta["shape"], meta["chunk_grid"]["configuration"]["chunk_shape"]
    enc = meta.get("chunk_key_encoding", {"name": "default"})
    sep = enc.get("configuration", {}).get("separator", "/" if enc["name"] == "default" else ".")
    prefix = "c" + sep if enc["name"] == "default" else ""
    name = lambda idx: f"{key}/{prefix}" + sep.join(map(str, idx))
  if not shape:
    return []
  grid = [math.ceil(s / c) for s, c in zip(shape, chunks)]
  inner = np.stack(np.meshgrid(*[np.arange(g) for g in grid[1:]], indexing="ij"), -1).reshape(-1, len(grid) - 1) \
      if len(grid) > 1 else np.zeros((1, 0), int)
  out = []
  for i in range(grid[0]):
    if any(name((i, *rest)) not in names for rest in inner.tolist()):
      out.append((i * chunks[0], min((i + 1) * chunks[0], shape[0])))
  return out


def _check_chunks(zip_path: str, keys: list[str]) -> None:
  for key in keys:
    gaps = missing_chunks(zip_path, key)
    if gaps:
      shown = ", ".join(f"{a}" if b == a + 1 else f"{a}-{b - 1}" for a, b in gaps[:5])
      raise ValueError(f"{zip_path}: array {key!r} lacks {len(gaps)} chunk(s), at steps {shown}"
                       f"{' ...' if len(gaps) > 5 else ''}: zarr would read them as its fill value (a black "
                       "frame / a zero pose); the file is damaged or was written with write_empty_chunks=False "
                       "(pass allow_missing_chunks=True if the fill value is real data)")


def _frames(img, start: int, end: int, zip_path: str, key: str) -> np.ndarray:
  """img[start:end] as uint8; a chunk that does not decode raises ValueError naming the step."""
  try:
    return np.asarray(img[start:end])
  except Exception:
    pass
  for t in range(start, end):  # find the frame that fails
    try:
      img[t:t + 1]
    except Exception as e:
      raise ValueError(f"{zip_path}: array {key!r} at step {t}: chunk does not decode (truncated or damaged "
                       f"JPEG-XL?): {type(e).__name__}: {e}") from None
  return np.asarray(img[start:end])


def _episode_ends(root, zip_path: str, T: int) -> np.ndarray:
  raw = np.asarray(_get(root, "meta/episode_ends", zip_path)[:])
  if raw.ndim != 1 or raw.dtype.kind not in "iu":
    raise ValueError(f"{zip_path}: meta/episode_ends must be a 1-D integer array (exclusive end step of each "
                     f"episode), got {raw.dtype} {list(raw.shape)} {raw.tolist()[:8]}")
  ends = raw.astype(np.int64)
  if len(ends) == 0 or np.any(np.diff(ends) <= 0) or ends[0] <= 0 or ends[-1] != T:
    raise ValueError(f"{zip_path}: meta/episode_ends must increase strictly from > 0 to T = {T}, got {ends.tolist()}")
  return ends


def iter_umi(zip_path: str, intrinsics: dict | str | None, *, camera_index: int = 0, robot_index: int = 0,
             max_gripper_width: float | None = None, gripper_tol: float = 0.05, task: str = "umi",
             source: str = "expert", hand_eye: np.ndarray = UMI_HAND_EYE, crop_ratio: float = 1.0,
             out_fov: float | None = None, min_length: int | None = None,
             allow_missing_chunks: bool = False) -> Iterator[Episode]:
  """Yields the validated episodes of a UMI replay buffer one at a time (module docstring).

  intrinsics: UMI's fisheye intrinsics JSON (path or dict) for an unrectified buffer; ignored when
  out_fov (degrees) says the buffer was rectified. Every check (arrays, shapes, episode_ends,
  missing chunks, gripper range) runs before the first episode is yielded; the zip is closed when
  the generator finishes or is closed."""
  if out_fov is None and intrinsics is None:
    raise ValueError("read_umi needs the GoPro intrinsics JSON, or out_fov= for a rectified buffer")
  store, root = _open(zip_path)
  try:
    cam_key = f"data/camera{camera_index}_rgb"
    keys = {n: f"data/robot{robot_index}_{n}" for n in ("eef_pos", "eef_rot_axis_angle", "gripper_width")}
    img = _get(root, cam_key, zip_path)
    for k in keys.values():
      _get(root, k, zip_path)
    if not allow_missing_chunks:
      _check_chunks(zip_path, ["meta/episode_ends", *keys.values(), cam_key])
    pos, rot = (np.asarray(root[keys[n]][:]) for n in ("eef_pos", "eef_rot_axis_angle"))
    width = np.asarray(root[keys["gripper_width"]][:]).reshape(-1)
    T = img.shape[0]
    for name, x, shape in (("eef_pos", pos, (T, 3)), ("eef_rot_axis_angle", rot, (T, 3)), ("gripper_width", width, (T,))):
      if x.shape != shape:
        raise ValueError(f"{zip_path}: data/robot{robot_index}_{name} has shape {list(x.shape)}, expected "
                         f"{list(shape)} (T = {T} frames in camera{camera_index}_rgb)")
    if img.dtype != np.uint8 or img.ndim != 4 or img.shape[-1] != 3:
      raise ValueError(f"{zip_path}: camera{camera_index}_rgb must be uint8 [T, H, W, 3], got {img.dtype} {list(img.shape)}")
    ends = _episode_ends(root, zip_path, T)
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
    del pos, rot, quat, width
    H, W = img.shape[1:3]
    cam = rectified_camera(out_fov, H, W) if out_fov is not None else umi_camera(intrinsics, H, W, crop_ratio=crop_ratio)
    camera = geometry.camera_to_dict(cam)
    extra = {"out_fov": float(out_fov)} if out_fov is not None else {}
  except BaseException:
    store.close()
    raise

  def episodes():
    try:
      start = 0
      for e, end in enumerate(ends.tolist()):
        p, gg = pose[start:end], g[start:end]
        nxt = np.concatenate([np.arange(1, len(p)), [len(p) - 1]])
        ep = {"image": _frames(img, start, end, zip_path, cam_key), "pose": p, "gripper": gg,
              "action": np.concatenate([p[nxt], gg[nxt, None]], -1).astype(np.float32),
              "task": task, "source": source, "camera": camera, "hand_eye": np.asarray(hand_eye, np.float32),
              "meta": {"umi_episode": e, "umi_file": os.path.basename(zip_path), "max_gripper_width": wmax, **extra}}
        yield validate_episode(ep, name=f"{zip_path}[{e}]", min_length=min_length)
        start = end
    finally:
      store.close()

  return episodes()


def read_umi(zip_path: str, intrinsics: dict | str | None, **kw: Any) -> list[Episode]:
  """Every episode of iter_umi(zip_path, intrinsics, **kw) in a list (holds all frames in memory:
  prefer iter_umi or import_umi for a real buffer)."""
  return list(iter_umi(zip_path, intrinsics, **kw))


def import_umi(zip_path: str, intrinsics: dict | str | None, out_path: str, **kw: Any) -> str:
  """iter_umi(zip_path, intrinsics, **kw) streamed into a new RLDS dataset at out_path (one episode in
  memory at a time); returns the round dir."""
  return rlds.write_episodes(out_path, iter_umi(zip_path, intrinsics, **kw))
