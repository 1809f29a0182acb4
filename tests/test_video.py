"""video.py: H.264 mp4 output (the codec read from the file's own header, checked against ffmpeg's and
OpenCV's view), GIFs and clips side by side."""

import subprocess

import cv2
import numpy as np
import pytest
from PIL import Image

from wmdagger_jax import video

imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")


def ffmpeg_stream_line(path) -> str:
  """ffmpeg's own description of the file's video stream ('Stream #0:0...: Video: h264 (High) (avc1 / ...')."""
  err = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(path)],
                       capture_output=True, text=True).stderr
  return next(l for l in err.splitlines() if "Video:" in l)


def frames(T=8, H=24, W=32, seed=0):
  rng = np.random.default_rng(seed)
  f = np.zeros((T, H, W, 3), np.uint8)
  for t in range(T):
    f[t, :, :, 0] = 25 * t
    f[t, 4:12, 4 + t:12 + t, 1] = 220
  return f + rng.integers(0, 8, f.shape, dtype=np.uint8)


def test_h264_sample_entry_and_playable_profile(tmp_path):
  clip = frames()
  p = video.write_mp4(clip, tmp_path / "a.mp4", fps=5)
  assert video.mp4_codec(p) == "avc1"
  line = ffmpeg_stream_line(p)
  assert "h264 (High)" in line and "avc1" in line and "yuv420p" in line, line
  data = p.read_bytes()
  assert data.index(b"moov") < data.index(b"mdat")  # faststart: playable while downloading
  cap = cv2.VideoCapture(str(p))  # OpenCV's own decoder reads it back
  got = []
  while True:
    ok, f = cap.read()
    if not ok:
      break
    got.append(f[..., ::-1])
  assert len(got) == len(clip)
  psnr = 10 * np.log10(255 ** 2 / np.mean((np.stack(got).astype(float) - clip) ** 2))
  assert psnr > 25, psnr  # crf 18 with 4:2:0 chroma on sharp colour edges
  back, fps = video.read_mp4(p)
  assert back.shape == clip.shape and fps == 5


def test_odd_sizes_are_padded_and_lossless_is_bit_exact(tmp_path):
  clip = frames(T=5, H=9, W=7)
  p = video.write_mp4(clip, tmp_path / "odd.mp4")
  back, _ = video.read_mp4(p)
  assert back.shape == (5, 10, 8, 3) and video.mp4_codec(p) == "avc1"
  q = video.write_mp4(clip, tmp_path / "exact.mp4", lossless=True)
  assert video.mp4_codec(q) == "avc1" and "High 4:4:4 Predictive" in ffmpeg_stream_line(q)
  np.testing.assert_array_equal(video.read_mp4(q)[0], clip)


def test_other_codecs_are_named_and_bad_input_refused(tmp_path):
  p = str(tmp_path / "old.mp4")
  vw = cv2.VideoWriter(p, cv2.VideoWriter_fourcc(*"mp4v"), 10, (16, 16))
  for f in frames(T=3, H=16, W=16):
    vw.write(f)
  vw.release()
  assert video.mp4_codec(p) == "mp4v"  # what the report wrote before: MPEG-4 Part 2
  (tmp_path / "junk.mp4").write_bytes(b"\x00\x00\x00\x10ftypisom" + b"\x00" * 4)
  with pytest.raises(ValueError, match="no video sample entry"):
    video.mp4_codec(tmp_path / "junk.mp4")
  with pytest.raises(ValueError, match=r"uint8 RGB frames"):
    video.write_mp4(np.zeros((2, 4, 4), np.uint8), tmp_path / "x.mp4")
  with pytest.raises(FileNotFoundError, match="none.mp4"):
    video.read_mp4(tmp_path / "none.mp4")


def test_videos_round_trip(tmp_path):
  """write_video's mp4 (read back by OpenCV) and GIF (Pillow), and side_by_side's layout."""
  T = 6
  frames = np.zeros((T, 32, 48, 3), np.uint8)
  for t in range(T):
    frames[t, :, :, 0] = 40 * t  # red ramps up over time
    frames[t, 8:24, 8:24, 1] = 200
  both = video.side_by_side(frames, frames[:, :, ::-1])
  assert both.shape == (T, 32, 98, 3) and (both[:, :, 48:50] == 255).all()
  mp4, gif = video.write_video(frames, tmp_path / "clip", fps=5)
  assert video.mp4_codec(mp4) == "avc1"  # H.264 (browsers play it), not MPEG-4 Part 2 ('mp4v')
  cap = cv2.VideoCapture(str(mp4))
  got = []
  while True:
    ok, f = cap.read()
    if not ok:
      break
    got.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
  assert len(got) == T
  # lossy codec: compare the mean red level per frame
  assert np.allclose([g[..., 0].mean() for g in got], [40 * t for t in range(T)], atol=6)
  im = Image.open(gif)
  assert im.n_frames == T
  with pytest.raises(ValueError, match="uint8"):
    video.write_video(frames.astype(np.float32), tmp_path / "bad")
