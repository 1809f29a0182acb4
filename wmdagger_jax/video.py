"""Frames to files: H.264 mp4 that browsers, Colab and GitHub play (imageio-ffmpeg), GIFs (Pillow),
PNG grids (OpenCV); `write_video` writes a clip as both mp4 and GIF.

imageio-ffmpeg ships a static ffmpeg (with libx264, libsvtav1 and libdav1d), so nothing has to be
installed on the system. Two encodings:
  - `lossless=False` (default): H.264 High profile, yuv420p, `-crf` quality, `+faststart` (the moov
    box first, so a browser starts playing before the download ends). Odd frame sizes are padded to
    even by repeating the last row / column (yuv420p needs even sizes).
  - `lossless=True`: libx264rgb with `-qp 0` (H.264 High 4:4:4 Predictive, RGB): decoded frames equal
    the input bit for bit; for datasets (LeRobot export), not for browsers.

`mp4_codec(path)` reads the codec from the file itself (the first sample entry of the video track's
`stsd` box: 'avc1' is H.264, 'av01' AV1, 'mp4v' MPEG-4 Part 2), without ffmpeg.
"""

from __future__ import annotations

import os
import pathlib
import struct

import numpy as np
from PIL import Image

# Boxes that hold other boxes on the path moov/trak/mdia/minf/stbl/stsd (ISO/IEC 14496-12).
_CONTAINERS = {b"moov", b"trak", b"mdia", b"minf", b"stbl"}


def _ffmpeg():
  # imageio-ffmpeg runs os.setpgrp in the forked child (preexec_fn) unless told not to: Python code
  # between fork and exec in a multithreaded (JAX) process can hang (imageio-ffmpeg issue 58), and
  # JAX warns about it. Without it, subprocess spawns ffmpeg with vfork/exec.
  os.environ.setdefault("IMAGEIO_FFMPEG_NO_PREVENT_SIGINT", "1")
  try:
    import imageio_ffmpeg
  except ImportError:
    raise ImportError("writing or reading mp4 needs imageio-ffmpeg (pip install imageio-ffmpeg)") from None
  return imageio_ffmpeg


def _check_frames(frames) -> np.ndarray:
  frames = np.asarray(frames)
  if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) == 0:
    raise ValueError(f"expected uint8 RGB frames [T >= 1, H, W, 3], got {frames.dtype} {list(frames.shape)}")
  return frames


def write_mp4(frames, path, *, fps: float = 10, crf: int = 18, lossless: bool = False) -> pathlib.Path:
  """frames uint8 [T, H, W, 3] (RGB) -> an H.264 mp4 at `path` (see the module docstring); returns it.
  fps: frames per second of playback; crf: libx264's constant rate factor (0 best .. 51 worst)."""
  frames = _check_frames(frames)
  if lossless:
    codec, pix_out, params = "libx264rgb", "rgb24", ["-qp", "0", "-preset", "medium"]
  else:
    codec, pix_out = "libx264", "yuv420p"
    params = ["-crf", str(int(crf)), "-preset", "medium", "-profile:v", "high", "-movflags", "+faststart"]
    pad = ((0, 0), (0, frames.shape[1] % 2), (0, frames.shape[2] % 2), (0, 0))
    if any(p[1] for p in pad):
      frames = np.pad(frames, pad, mode="edge")
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  h, w = frames.shape[1:3]
  writer = _ffmpeg().write_frames(str(path), (w, h), pix_fmt_in="rgb24", pix_fmt_out=pix_out, fps=fps,
                                  quality=None, codec=codec, macro_block_size=1, output_params=params,
                                  ffmpeg_log_level="error")
  writer.send(None)
  try:
    for f in frames:
      writer.send(np.ascontiguousarray(f).tobytes())
  finally:
    writer.close()
  return path


def read_mp4(path) -> tuple[np.ndarray, float]:
  """Every frame of the mp4 (any codec ffmpeg decodes: H.264, AV1, ...) as uint8 RGB [T, H, W, 3], and
  its frame rate. Raises FileNotFoundError / ValueError naming the file."""
  path = pathlib.Path(path)
  if not path.exists():
    raise FileNotFoundError(f"video {str(path)!r} does not exist")
  try:
    gen = _ffmpeg().read_frames(str(path), pix_fmt="rgb24")
    meta = gen.__next__()
    w, h = meta["size"]
    frames = [np.frombuffer(b, np.uint8).reshape(h, w, 3) for b in gen]
  except (RuntimeError, OSError, StopIteration) as e:
    raise ValueError(f"{path}: not a readable video ({type(e).__name__}: {e})") from None
  if not frames:
    raise ValueError(f"{path}: no video frames")
  return np.stack(frames), float(meta.get("fps", 0.0))


def _boxes(data: bytes, start: int, end: int):
  """(type, payload start, box end) of the boxes in data[start:end]."""
  i = start
  while i + 8 <= end:
    size, kind = struct.unpack(">I4s", data[i:i + 8])
    head = 8
    if size == 1:  # 64-bit size follows
      size, head = struct.unpack(">Q", data[i + 8:i + 16])[0], 16
    elif size == 0:  # to the end of the enclosing box
      size = end - i
    if size < head or i + size > end:
      raise ValueError(f"malformed mp4 box {kind!r} at byte {i}")
    yield kind, i + head, i + size
    i += size


def mp4_codec(path) -> str:
  """The four-character sample entry of the first video track ('avc1' for H.264, 'av01', 'mp4v', ...),
  read from the file's moov/trak/mdia/minf/stbl/stsd box. ValueError if the file has none."""
  data = pathlib.Path(path).read_bytes()

  def find(start, end, depth=0):
    for kind, a, b in _boxes(data, start, end):
      if kind == b"stsd":  # full box (4 bytes version/flags), u32 entry count, then sample entries
        entries = list(_boxes(data, a + 8, b))
        if entries:
          return entries[0][0].decode("latin-1")
      elif kind in _CONTAINERS and depth < 8:
        hdlr = [d for k, d, _ in _boxes(data, a, b) if k == b"hdlr"] if kind == b"mdia" else None
        if hdlr and data[hdlr[0] + 8:hdlr[0] + 12] != b"vide":
          continue  # an audio or other track
        found = find(a, b, depth + 1)
        if found:
          return found
    return None

  codec = find(0, len(data))
  if codec is None:
    raise ValueError(f"{path}: no video sample entry (moov/.../stsd) found")
  return codec


# ----------------------------------------------------------------------------------------------------
# GIF + mp4 clips and PNG grids


def write_video(frames, path, fps: int = 10, scale: int = 1) -> list[pathlib.Path]:
  """frames uint8 [T, H, W, 3] (RGB) -> path.mp4 (H.264, yuv420p) and path.gif (Pillow); returns both.
  scale: integer upscaling (pixel repetition) of small simulator frames."""
  frames = np.asarray(frames)
  if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
    raise ValueError(f"write_video expects uint8 frames [T, H, W, 3], got {frames.dtype} {frames.shape}")
  if scale > 1:
    frames = frames.repeat(scale, axis=1).repeat(scale, axis=2)
  path = pathlib.Path(path).with_suffix("")
  path.parent.mkdir(parents=True, exist_ok=True)
  mp4, gif = path.with_suffix(".mp4"), path.with_suffix(".gif")
  imgs = [Image.fromarray(f) for f in frames]
  imgs[0].save(gif, save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0)
  try:
    write_mp4(frames, mp4, fps=fps)
  except ImportError as e:  # an environment without imageio-ffmpeg (a declared dependency): GIF only
    _warn_once(f"{e}; writing GIFs only")
    return [gif]
  return [mp4, gif]


_WARNED: set = set()


def _warn_once(msg: str) -> None:
  if msg not in _WARNED:
    _WARNED.add(msg)
    print(f"warning: {msg}")


def side_by_side(*clips, gap: int = 2):
  """Clips uint8 [T, H, W, 3] (same T, H) -> one clip with the frames side by side, white gaps."""
  clips = [np.asarray(c) for c in clips]
  T, H = clips[0].shape[:2]
  sep = np.full((T, H, gap, 3), 255, np.uint8)
  parts = []
  for i, c in enumerate(clips):
    if c.shape[:2] != (T, H):
      raise ValueError(f"clip {i} has shape {c.shape}, expected [T={T}, H={H}, ...]")
    parts += ([sep] if i else []) + [c]
  return np.concatenate(parts, axis=2)


def write_png(path, rows: list[np.ndarray]) -> None:
  """rows: list of uint8 [N, H, W, 3] of equal shape -> one grid PNG (a row per entry)."""
  import cv2  # lazy: OpenCV's import is slow and only the PNG grids need it
  grid = np.concatenate([np.concatenate(list(r), axis=1) for r in rows], axis=0)
  pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
  cv2.imwrite(str(path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
