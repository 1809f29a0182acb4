"""UMI import from a replay buffer written here in UMI's layout (zarr v2 zip, JPEG-XL frames)."""

import json
import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

zarr = pytest.importorskip("zarr")
imagecodecs_numcodecs = pytest.importorskip("imagecodecs.numcodecs")
import cv2  # noqa: E402
import numcodecs  # noqa: E402

from wmdagger_jax.data import rlds, umi  # noqa: E402
from wmdagger_jax.data.episodes import episodes_equal  # noqa: E402

# UMI's GoPro 2.7k intrinsics (example/calibration/gopro_intrinsics_2_7k.json of the UMI repo).
INTRINSICS = {
    "final_reproj_error": 0.2916, "fps": 59.94, "image_height": 2028, "image_width": 2704,
    "intrinsic_type": "FISHEYE", "nr_calib_images": 59, "stabelized": False,
    "intrinsics": {"aspect_ratio": 1.0029788958491257, "focal_length": 796.8544625226342,
                   "principal_pt_x": 1354.4265245977356, "principal_pt_y": 1011.4847310011687,
                   "radial_distortion_1": -0.02196117964405394, "radial_distortion_2": -0.018959717016668237,
                   "radial_distortion_3": 0.001693880829392453, "radial_distortion_4": -0.00016807228608000285,
                   "skew": 0.0}}


def write_umi_zip(path, ends, H=16, W=16, seed=0, widths=None, drop=None, ends_dtype="int64"):
  """A replay buffer as UMI's 07_generate_replay_buffer.py lays it out (zarr v2, zip store)."""
  imagecodecs_numcodecs.register_codecs(verbose=False)
  rng = np.random.default_rng(seed)
  T = int(np.ceil(ends[-1]))
  data = {
      "camera0_rgb": rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8),
      "robot0_eef_pos": rng.normal(size=(T, 3)).astype(np.float32),
      "robot0_eef_rot_axis_angle": (Rotation.random(T, random_state=seed).as_rotvec()).astype(np.float32),
      "robot0_gripper_width": (rng.uniform(0.0, 0.08, (T, 1)) if widths is None else widths).astype(np.float32),
      "robot0_demo_start_pose": rng.normal(size=(T, 6)),
      "robot0_demo_end_pose": rng.normal(size=(T, 6)),
  }
  store = zarr.storage.ZipStore(path, mode="w")
  root = zarr.open_group(store=store, mode="w", zarr_format=2)
  for k, v in data.items():
    if k == drop:
      continue
    if k.endswith("_rgb"):
      a = root.create_array(f"data/{k}", shape=v.shape, chunks=(1,) + v.shape[1:], dtype=v.dtype,
                            compressors=imagecodecs_numcodecs.Jpegxl(level=100, lossless=True))
    else:
      a = root.create_array(f"data/{k}", shape=v.shape, chunks=v.shape, dtype=v.dtype,
                            compressors=numcodecs.Blosc("lz4"))
    a[:] = v
  root.create_array("meta/episode_ends", shape=(len(ends),), dtype=ends_dtype)[:] = np.asarray(ends, ends_dtype)
  store.close()
  return data


@pytest.fixture
def umi_zip(tmp_path):
  path = str(tmp_path / "dataset.zarr.zip")
  intr = str(tmp_path / "gopro_intrinsics_2_7k.json")
  with open(intr, "w") as f:
    json.dump(INTRINSICS, f)
  return path, intr, write_umi_zip(path, [3, 7, 12])


def test_zip_is_umi_layout(umi_zip):
  import zipfile
  names = zipfile.ZipFile(umi_zip[0]).namelist()
  meta = json.loads(zipfile.ZipFile(umi_zip[0]).read("data/camera0_rgb/.zarray"))
  assert meta["zarr_format"] == 2 and meta["compressor"]["id"] == "imagecodecs_jpegxl"
  assert "meta/episode_ends/.zarray" in names


def test_read_umi(umi_zip):
  path, intr, data = umi_zip
  eps = umi.read_umi(path, intr, task="cup")
  assert [len(e["image"]) for e in eps] == [3, 4, 5]
  wmax = data["robot0_gripper_width"].max()
  for ep, (s, e) in zip(eps, [(0, 3), (3, 7), (7, 12)]):
    np.testing.assert_array_equal(ep["image"], data["camera0_rgb"][s:e])  # lossless JPEG-XL
    np.testing.assert_array_equal(ep["pose"][:, :3], data["robot0_eef_pos"][s:e])
    R_ref = Rotation.from_rotvec(data["robot0_eef_rot_axis_angle"][s:e].astype(np.float64)).as_matrix()
    R = Rotation.from_quat(ep["pose"][:, 3:7], scalar_first=True).as_matrix()
    np.testing.assert_allclose(R, R_ref, atol=1e-5)
    np.testing.assert_allclose(ep["gripper"], data["robot0_gripper_width"][s:e, 0] / wmax, rtol=1e-6)
    # action[t] = state at t + 1; the last step holds.
    np.testing.assert_array_equal(ep["action"][:-1, :7], ep["pose"][1:])
    np.testing.assert_array_equal(ep["action"][:-1, 7], ep["gripper"][1:])
    np.testing.assert_array_equal(ep["action"][-1], np.append(ep["pose"][-1], ep["gripper"][-1]))
    assert ep["task"] == "cup" and ep["camera"]["model"] == "fisheye"
  np.testing.assert_allclose(eps[0]["hand_eye"][:3, 3], [0, -0.086, -0.21965])


@pytest.mark.parametrize("H,W", [(16, 16), (12, 16)])
def test_camera_matches_crop_and_resize_of_the_full_frame(H, W):
  cam = umi.umi_camera(INTRINSICS, H, W)
  it = INTRINSICS["intrinsics"]
  K_full = np.array([[it["focal_length"], 0, it["principal_pt_x"]], [0, it["focal_length"], it["principal_pt_y"]], [0, 0, 1]])
  D = np.array([it[f"radial_distortion_{i}"] for i in range(1, 5)])
  pts = np.random.default_rng(0).normal(size=(1, 50, 3)) * [1, 1, 0.2] + [0, 0, 1.0]
  full, _ = cv2.fisheye.projectPoints(pts, np.zeros(3), np.zeros(3), K_full, D)
  ch, cw = 2028, round(2028 / H * W)  # UMI's get_image_transform: centre crop, then resize
  expect = (full[0] - [(2704 - cw) // 2, 0]) * [W / cw, H / ch]
  ours, _ = cv2.fisheye.projectPoints(pts, np.zeros(3), np.zeros(3), np.asarray(cam.K, np.float64),
                                      np.asarray(cam.dist, np.float64))
  np.testing.assert_allclose(ours[0], expect, atol=1e-3)
  assert (cam.height, cam.width) == (H, W)


def test_import_umi_writes_rlds(umi_zip, tmp_path):
  path, intr, _ = umi_zip
  d = umi.import_umi(path, intr, str(tmp_path / "rlds"), max_gripper_width=0.1)
  back = rlds.read_episodes(str(tmp_path / "rlds"))
  eps = umi.read_umi(path, intr, max_gripper_width=0.1)
  assert len(back) == 3 and all(episodes_equal(a, b) for a, b in zip(eps, back))
  assert os.path.basename(d) == "round_000"


def test_bad_umi_files(tmp_path):
  intr = dict(INTRINSICS)
  p = str(tmp_path / "a.zarr.zip")
  write_umi_zip(p, [3, 7], drop="robot0_eef_pos")
  with pytest.raises(ValueError, match=r"missing array 'data/robot0_eef_pos'"):
    umi.read_umi(p, intr)
  p = str(tmp_path / "b.zarr.zip")
  write_umi_zip(p, [3, 3, 7])
  with pytest.raises(ValueError, match="episode_ends must increase strictly"):
    umi.read_umi(p, intr)
  p = str(tmp_path / "c.zarr.zip")
  write_umi_zip(p, [4, 7], widths=np.linspace(0, 0.09, 7)[:, None])
  with pytest.raises(ValueError, match=r"gripper_width at step 6 is 0.09\d* m, outside \[0, max_gripper_width = 0.08\]"):
    umi.read_umi(p, intr, max_gripper_width=0.08)
  eps = umi.read_umi(p, intr, max_gripper_width=0.0875)  # 0.09 / 0.0875 - 1 < 5 %: clipped to 1
  assert eps[1]["gripper"][-1] == 1.0
  with pytest.raises(ValueError, match="intrinsic_type must be 'FISHEYE'"):
    umi.read_umi(p, {**intr, "intrinsic_type": "PINHOLE"})
  with pytest.raises(FileNotFoundError):
    umi.read_umi(str(tmp_path / "none.zip"), intr)


def rewrite_zip(src, dst, drop=(), edit=None):
  """A copy of the zip `src` without the entries in `drop`, entry bytes passed through edit(name, data)."""
  import zipfile
  with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
    for info in zin.infolist():
      if info.filename in drop:
        continue
      data = zin.read(info.filename)
      zout.writestr(info, edit(info.filename, data) if edit else data)
  return dst


def test_rectified_buffer_is_a_pinhole_of_the_out_fov(tmp_path):
  """UMI's --out_fov buffers: the camera must be FisheyeRectConverter's out_K; checked through OpenCV's
  own rectification map of the full-resolution GoPro fisheye."""
  p = str(tmp_path / "rect.zarr.zip")
  write_umi_zip(p, [3, 6], H=16, W=20)
  eps = umi.read_umi(p, None, out_fov=90.0)
  cam = eps[0]["camera"]
  assert cam["model"] == "pinhole" and eps[0]["meta"]["out_fov"] == 90.0 and not any(cam["dist"])
  it = INTRINSICS["intrinsics"]
  K_full = np.array([[it["focal_length"], 0, it["principal_pt_x"]], [0, it["focal_length"], it["principal_pt_y"]], [0, 0, 1]])
  D = np.array([it[f"radial_distortion_{i}"] for i in range(1, 5)])
  out_K = np.array([[8 / np.tan(np.pi / 4), 0, 10], [0, 8 / np.tan(np.pi / 4), 8], [0, 0, 1]])  # f = (H/2)/tan(fov/2)
  map_x, map_y = cv2.fisheye.initUndistortRectifyMap(K_full, D, np.eye(3), out_K, (20, 16), cv2.CV_32FC1)
  pts = np.random.default_rng(1).normal(size=(1, 30, 3)) * [0.4, 0.4, 0.1] + [0, 0, 1.0]
  full, _ = cv2.fisheye.projectPoints(pts, np.zeros(3), np.zeros(3), K_full, D)  # where the GoPro saw them
  K = np.asarray(cam["K"])
  uv = (pts[0, :, :2] / pts[0, :, 2:]) @ K[:2, :2].T + K[:2, 2]  # where our pinhole puts them
  ui, vi = np.round(uv).astype(int).T
  ok = (ui >= 0) & (ui < 20) & (vi >= 0) & (vi < 16)
  assert ok.sum() > 10
  # the rectified pixel at our projection samples the full frame where the fisheye projected the point
  got = np.stack([map_x[vi[ok], ui[ok]], map_y[vi[ok], ui[ok]]], -1)
  du = np.abs(got - full[0][ok]).max()
  assert du < 0.6 * it["focal_length"] / 8, du  # within about half an output pixel (full-res px per out px)
  with pytest.raises(ValueError, match="out_fov must be"):
    umi.read_umi(p, None, out_fov=180)
  with pytest.raises(ValueError, match="needs the GoPro intrinsics JSON, or out_fov="):
    umi.read_umi(p, None)


@pytest.mark.parametrize("array,chunk,steps", [("camera0_rgb", "4.0.0.0", "4"), ("robot0_eef_pos", "0.0", "0-6")])
def test_missing_chunk_is_an_error_not_a_black_frame(tmp_path, array, chunk, steps):
  src = str(tmp_path / "a.zarr.zip")
  data = write_umi_zip(src, [3, 7])
  p = rewrite_zip(src, str(tmp_path / "b.zarr.zip"), drop={f"data/{array}/{chunk}"})
  with pytest.raises(ValueError, match=rf"array 'data/{array}' lacks 1 chunk\(s\), at steps {steps}: zarr would "
                                       r"read them as its fill value \(a black frame / a zero pose\)"):
    umi.read_umi(p, INTRINSICS)
  if array == "camera0_rgb":  # what zarr does when asked to: a black frame at step 4
    eps = umi.read_umi(p, INTRINSICS, allow_missing_chunks=True)
    assert (eps[1]["image"][1] == 0).all() and not (data["camera0_rgb"][4] == 0).all()


def test_non_integer_episode_ends_are_refused(tmp_path):
  p = str(tmp_path / "a.zarr.zip")
  write_umi_zip(p, [3.5, 7.0], ends_dtype="float64")  # int64 would truncate 3.5 to 3 without a word
  with pytest.raises(ValueError, match=r"meta/episode_ends must be a 1-D integer array .* got float64 \[2\] \[3.5, 7.0\]"):
    umi.read_umi(p, INTRINSICS)


def test_truncated_jpegxl_chunk_names_file_and_step(tmp_path):
  src = str(tmp_path / "a.zarr.zip")
  write_umi_zip(src, [3, 7])
  p = rewrite_zip(src, str(tmp_path / "b.zarr.zip"),
                  edit=lambda n, d: d[: len(d) // 2] if n == "data/camera0_rgb/5.0.0.0" else d)
  it = umi.iter_umi(p, INTRINSICS)
  assert len(next(it)["image"]) == 3  # the first episode is fine
  with pytest.raises(ValueError, match=rf"{p}: array 'data/camera0_rgb' at step 5: chunk does not decode"):
    next(it)


def test_episodes_are_streamed_in_bounded_memory(tmp_path):
  """100 episodes: the peak of Python-tracked memory (numpy buffers included) while iterating over all
  of them is that of iterating over the first 10, and a fraction of the buffer's decoded frames."""
  import tracemalloc
  p = str(tmp_path / "big.zarr.zip")
  write_umi_zip(p, np.cumsum(np.full(100, 5)), H=48, W=48)
  umi.read_umi(str(tmp_path / "big.zarr.zip"), INTRINSICS, max_gripper_width=1.0)  # warm-up: imports, jit

  def peak(n_eps):
    tracemalloc.start()
    it = umi.iter_umi(p, INTRINSICS)
    total = sum(next(it)["image"].nbytes for _ in range(n_eps))
    it.close()
    _, top = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return top, total

  p10, _ = peak(10)
  p100, total = peak(100)
  assert total == 500 * 48 * 48 * 3
  assert p100 < 1.5 * p10 and p100 < total / 2, (p10, p100, total)
