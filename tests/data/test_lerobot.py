"""LeRobot v3.0 export read back with pyarrow / pandas / OpenCV, import round trips, a v2.1 layout made here."""

import json
import os

import cv2
import numpy as np
import pytest

from wmdagger_jax import video
from wmdagger_jax.data import lerobot
from wmdagger_jax.data.episodes import episodes_equal

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
pytest.importorskip("imageio_ffmpeg")


def smooth_episode(make_episode, seed, T, H=16, W=24):
  """A valid episode whose frames are smooth (lossy H.264 keeps them close)."""
  ep = make_episode(np.random.default_rng(seed), T, H=H, W=W, sim_state=False, meta={"success": bool(seed % 2)})
  yy, xx = np.mgrid[:H, :W]
  ep["image"] = np.stack([np.stack([(8 * xx + 20 * t) % 256, 8 * yy + 0 * xx, 0 * xx + 40 * seed], -1)
                          for t in range(T)]).astype(np.uint8)
  return ep


@pytest.fixture
def eps(make_episode):
  out = [smooth_episode(make_episode, i, T) for i, T in enumerate((3, 5, 2))]
  out[2]["task"] = "pick"
  return out


def read_frames_cv2(path):
  cap, out = cv2.VideoCapture(str(path)), []
  while True:
    ok, f = cap.read()
    if not ok:
      return np.stack(out)
    out.append(f[..., ::-1])


def test_export_layout_read_by_pyarrow_pandas_opencv(tmp_path, eps):
  root = lerobot.export_lerobot(iter(eps), str(tmp_path / "lr"), fps=15, lossless=True)
  info = json.load(open(os.path.join(root, "meta", "info.json")))
  assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 3 and info["total_frames"] == 10
  assert info["features"]["observation.images.wrist"]["shape"] == [16, 24, 3]
  assert info["total_tasks"] == 2 and info["splits"] == {"train": "0:3"}
  data = pq.read_table(os.path.join(root, "data", "chunk-000", "file-000.parquet")).to_pydict()
  state = np.asarray(data["observation.state"], np.float32)
  np.testing.assert_array_equal(state[:, :7], np.concatenate([e["pose"] for e in eps]))
  np.testing.assert_array_equal(state[:, 7], np.concatenate([e["gripper"] for e in eps]))
  np.testing.assert_array_equal(np.asarray(data["action"], np.float32), np.concatenate([e["action"] for e in eps]))
  assert data["episode_index"] == [0] * 3 + [1] * 5 + [2] * 2 and data["index"] == list(range(10))
  np.testing.assert_allclose(data["timestamp"], [t / 15 for t in [0, 1, 2, 0, 1, 2, 3, 4, 0, 1]], rtol=1e-6)
  assert data["task_index"] == [0] * 8 + [1] * 2
  pd = pytest.importorskip("pandas")
  tasks = pd.read_parquet(os.path.join(root, "meta", "tasks.parquet"))  # LeRobot's load_tasks
  assert tasks.index.name == "task" and tasks.loc["push", "task_index"] == 0 and tasks.loc["pick", "task_index"] == 1
  rows = pq.read_table(os.path.join(root, "meta", "episodes", "chunk-000", "file-000.parquet")).to_pylist()
  assert [(r["episode_index"], r["length"], r["dataset_from_index"], r["dataset_to_index"]) for r in rows] == \
      [(0, 3, 0, 3), (1, 5, 3, 8), (2, 2, 8, 10)]
  for e, r in zip(eps, rows):
    mp4 = os.path.join(root, info["video_path"].format(
        video_key="observation.images.wrist", chunk_index=r["videos/observation.images.wrist/chunk_index"],
        file_index=r["videos/observation.images.wrist/file_index"]))
    assert video.mp4_codec(mp4) == "avc1"
    np.testing.assert_array_equal(read_frames_cv2(mp4), e["image"])  # lossless: OpenCV's decoder gives the frames back
    assert r["videos/observation.images.wrist/to_timestamp"] == pytest.approx(len(e["image"]) / 15)
  stats = json.load(open(os.path.join(root, "meta", "stats.json")))
  np.testing.assert_allclose(stats["action"]["mean"], np.concatenate([e["action"] for e in eps]).mean(0), rtol=1e-5)


@pytest.mark.parametrize("lossless", [True, False])
def test_round_trip(tmp_path, eps, lossless):
  root = lerobot.export_lerobot(eps, str(tmp_path / "lr"), fps=10, lossless=lossless)
  back = lerobot.read_lerobot(root)
  assert len(back) == 3
  for a, b in zip(eps, back):
    if lossless:
      assert episodes_equal(a, b), sorted(set(a) ^ set(b))
    else:
      psnr = 10 * np.log10(255 ** 2 / np.mean((a["image"].astype(float) - b["image"]) ** 2))
      assert psnr > 35, psnr
      assert episodes_equal({**a, "image": b["image"]}, b)
  assert not [n for n in os.listdir(tmp_path) if n.startswith(".tmp-")]
  with pytest.raises(FileExistsError):
    lerobot.export_lerobot(eps, root)


def test_v21_layout_made_here(tmp_path, eps):
  """LeRobot v2.1 (per-episode parquet and mp4, episodes.jsonl / tasks.jsonl), written without our exporter,
  with a foreign state (joint angles) mapped by transform=."""
  root = tmp_path / "v21"
  (root / "meta").mkdir(parents=True)
  key = "observation.images.cam"
  info = {"codebase_version": "v2.1", "fps": 10, "chunks_size": 1000, "total_episodes": 2,
          "data_path": lerobot.V2_DATA, "video_path": lerobot.V2_VIDEO,
          "features": {key: {"dtype": "video", "shape": [16, 24, 3]}, "observation.state": {"dtype": "float32", "shape": [6]},
                       "action": {"dtype": "float32", "shape": [6]}}}
  (root / "meta" / "info.json").write_text(json.dumps(info))
  (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "push"}) + "\n")
  lines = []
  for e, ep in enumerate(eps[:2]):
    T = len(ep["image"])
    d = root / "data" / "chunk-000"
    d.mkdir(parents=True, exist_ok=True)
    joints = np.random.default_rng(e).normal(size=(T, 6)).astype(np.float32)
    order = np.arange(T)[::-1]  # rows stored out of order: the reader sorts by frame_index
    pq.write_table(pa.table({"observation.state": joints[order].tolist(), "action": joints[order].tolist(),
                             "timestamp": (order / 10).astype(np.float32), "frame_index": order,
                             "episode_index": np.full(T, e), "index": order, "task_index": np.zeros(T, np.int64)}),
                   str(d / f"episode_{e:06d}.parquet"))
    video.write_mp4(ep["image"], root / "videos" / "chunk-000" / key / f"episode_{e:06d}.mp4", fps=10, lossless=True)
    lines.append(json.dumps({"episode_index": e, "tasks": ["push"], "length": T}))
  (root / "meta" / "episodes.jsonl").write_text("\n".join(lines) + "\n")

  with pytest.raises(ValueError, match=r"observation.state \[6\] / action \[6\]: expected \[8\] each .* transform="):
    lerobot.read_lerobot(str(root))

  def joints_to_ours(cols, row):  # a stand-in forward kinematics: the first episode's poses
    T = len(cols["image"])
    src = eps[int(row["episode_index"])]
    return {"image": cols["image"], "pose": src["pose"][:T], "gripper": src["gripper"][:T], "action": src["action"][:T],
            "task": row["tasks"][0], "meta": {"joints0": cols["observation.state"][0].tolist()}}

  defaults = {"source": "expert", "camera": eps[0]["camera"], "hand_eye": eps[0]["hand_eye"]}
  back = lerobot.read_lerobot(str(root), transform=joints_to_ours, defaults=defaults)
  for e, (a, b) in enumerate(zip(eps, back)):
    np.testing.assert_array_equal(a["image"], b["image"])
    joints = np.random.default_rng(e).normal(size=(len(a["image"]), 6)).astype(np.float32)
    assert b["meta"]["joints0"] == joints[0].tolist()  # frame 0 after sorting
  with pytest.raises(FileNotFoundError, match="meta/info.json does not exist"):
    lerobot.read_lerobot(str(tmp_path))
