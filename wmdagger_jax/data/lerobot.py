"""LeRobot datasets (parquet + mp4 + meta/info.json) <-> episodes, with pyarrow and imageio-ffmpeg only.

Export (`export_lerobot`) writes LeRobot's v3.0 layout (what lerobot >= 0.4 reads):
  meta/info.json                     codebase_version "v3.0", fps, features, counts, path templates
  meta/stats.json                    min / max / mean / std / count of every feature
  meta/tasks.parquet                 task_index, indexed by the task string (pandas index "task")
  meta/episodes/chunk-000/file-000.parquet  one row per episode: episode_index, tasks, length,
      data/{chunk,file}_index, dataset_{from,to}_index, videos/<key>/{chunk_index, file_index,
      from_timestamp, to_timestamp}, meta/episodes/{chunk,file}_index, and wmdagger/{source, camera,
      hand_eye, meta} (JSON text: what our episode contract needs beyond LeRobot's)
  data/chunk-000/file-000.parquet    one row per frame: observation.state float32 [8] = [pose (t
      metres, q wxyz), gripper], action float32 [8], timestamp (s) = frame_index / fps,
      frame_index, episode_index, index, task_index (int64), next.reward if every episode has one
  videos/observation.images.wrist/chunk-CCC/file-FFF.mp4   one H.264 file per episode (file index =
      episode index, 1000 per chunk), from_timestamp 0
sim_state is not exported (LeRobot has no place for it). Images go through H.264: yuv420p (crf
`crf`, even sizes) by default, bit-exact with `lossless=True` (libx264rgb, qp 0).

Import (`iter_lerobot`) reads v3.0 and v2.x (v2: data/chunk-CCC/episode_EEEEEE.parquet,
videos/chunk-CCC/<key>/episode_EEEEEE.mp4, meta/episodes.jsonl, meta/tasks.jsonl): videos (any codec
ffmpeg decodes, AV1 included: LeRobot's default) or `image` features (PNG/JPEG bytes in the parquet).
Frames are picked by timestamp: frame round((from_timestamp + timestamp) * fps) of the file. A
foreign dataset whose state/action are not our [pose, gripper] layout goes through `transform(cols,
episode_row) -> fields` (cols: {feature: [T, ...] array, the image key: uint8 [T, H, W, 3]}).
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from wmdagger_jax import video
from wmdagger_jax.data.episodes import Episode, validate_episode

IMAGE_KEY = "observation.images.wrist"
NAMES = ["x", "y", "z", "qw", "qx", "qy", "qz", "gripper"]
CHUNK = 1000
V3_DATA = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V3_VIDEO = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V2_DATA = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V2_VIDEO = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"


def _pa():
  try:
    import pyarrow as pa
    import pyarrow.parquet as pq
  except ImportError:
    raise ImportError("LeRobot import/export needs pyarrow (installed with tensorflow-datasets)") from None
  return pa, pq


def _vec(pa, rows: np.ndarray):
  """float32 [N, D] -> arrow fixed_size_list<float>[D] (HF datasets' Sequence(length=D))."""
  rows = np.ascontiguousarray(rows, np.float32)
  return pa.FixedSizeListArray.from_arrays(pa.array(rows.reshape(-1)), rows.shape[1])


def _stats(x: np.ndarray, axis=0) -> dict:
  x = np.asarray(x, np.float64)
  return {"min": x.min(axis).tolist(), "max": x.max(axis).tolist(), "mean": x.mean(axis).tolist(),
          "std": x.std(axis).tolist(), "count": [int(x.shape[0])]}


def _tasks_table(pa, tasks: list[str]):
  """meta/tasks.parquet as pandas writes a DataFrame indexed by "task" (LeRobot reads it with pandas)."""
  pandas_meta = {"index_columns": ["task"], "column_indexes": [], "columns": [
      {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
      {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}],
      "creator": {"library": "wmdagger_jax"}, "pandas_version": "2.2.0"}
  t = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
  return t.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def export_lerobot(episodes: Iterable[Episode], root: str, *, fps: int = 10, lossless: bool = False, crf: int = 18,
                   robot_type: str | None = None) -> str:
  """Writes episodes (consumed one at a time: only the low-dimensional columns are kept) as a LeRobot
  v3.0 dataset at `root` (must not exist; written to a temporary folder, then renamed); returns root.
  fps: the frames per second the timestamps and videos use. Episodes are validated first (ValueError
  naming the episode); one image size for all."""
  pa, pq = _pa()
  if os.path.exists(root):
    raise FileExistsError(f"{root} exists")
  if int(fps) != fps or fps <= 0:
    raise ValueError(f"fps must be a positive integer (LeRobot's info.json), got {fps}")
  parent = os.path.dirname(os.path.abspath(root))
  os.makedirs(parent, exist_ok=True)
  tmp = os.path.join(parent, f".tmp-{os.path.basename(root)}-{uuid.uuid4().hex[:8]}")
  try:
    cols = {k: [] for k in ("state", "action", "reward", "episode_index", "frame_index", "task_index")}
    rows, tasks, shape, img_stats = [], [], None, []
    for e, ep in enumerate(episodes):
      arrays = ("image", "pose", "gripper", "action", "hand_eye", "reward")
      ep = validate_episode({k: np.asarray(v) if k in arrays else v for k, v in ep.items()}, name=str(e))
      T, H, W = ep["image"].shape[:3]
      shape = shape or (H, W)
      if (H, W) != shape:
        raise ValueError(f"episode {e}: field 'image': expected {shape[0]}x{shape[1]} as episode 0, got {H}x{W}")
      if not lossless and (H % 2 or W % 2):
        raise ValueError(f"episode {e}: field 'image': H.264 yuv420p needs even sizes, got {H}x{W} (lossless=True "
                         "keeps odd sizes)")
      if ep["task"] not in tasks:
        tasks.append(ep["task"])
      rel = V3_VIDEO.format(video_key=IMAGE_KEY, chunk_index=e // CHUNK, file_index=e % CHUNK)
      video.write_mp4(ep["image"], os.path.join(tmp, rel), fps=fps, lossless=lossless, crf=crf)
      img_stats.append(ep["image"].reshape(-1, 3).astype(np.float64) / 255)
      start = sum(len(x) for x in cols["state"])
      cols["state"].append(np.concatenate([ep["pose"], ep["gripper"][:, None]], -1))
      cols["action"].append(ep["action"])
      cols["reward"].append(ep.get("reward"))
      cols["episode_index"].append(np.full(T, e, np.int64))
      cols["frame_index"].append(np.arange(T, dtype=np.int64))
      cols["task_index"].append(np.full(T, tasks.index(ep["task"]), np.int64))
      rows.append({"episode_index": e, "tasks": [ep["task"]], "length": T, "data/chunk_index": 0,
                   "data/file_index": 0, "dataset_from_index": start, "dataset_to_index": start + T,
                   f"videos/{IMAGE_KEY}/chunk_index": e // CHUNK, f"videos/{IMAGE_KEY}/file_index": e % CHUNK,
                   f"videos/{IMAGE_KEY}/from_timestamp": 0.0, f"videos/{IMAGE_KEY}/to_timestamp": T / fps,
                   "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                   "wmdagger/source": ep["source"], "wmdagger/camera": json.dumps(ep["camera"], sort_keys=True),
                   "wmdagger/hand_eye": json.dumps(np.asarray(ep["hand_eye"], np.float64).tolist()),
                   "wmdagger/meta": json.dumps(ep.get("meta", {}), sort_keys=True)})
      del ep
    if not rows:
      raise ValueError("export_lerobot needs at least one episode")
    state, action = np.concatenate(cols["state"]), np.concatenate(cols["action"])
    frame_index, N = np.concatenate(cols["frame_index"]), len(state)
    data = {"observation.state": _vec(pa, state), "action": _vec(pa, action),
            "timestamp": pa.array((frame_index / fps).astype(np.float32)), "frame_index": pa.array(frame_index),
            "episode_index": pa.array(np.concatenate(cols["episode_index"])),
            "index": pa.array(np.arange(N, dtype=np.int64)), "task_index": pa.array(np.concatenate(cols["task_index"]))}
    has_reward = all(r is not None for r in cols["reward"])
    if has_reward:
      data["next.reward"] = pa.array(np.concatenate(cols["reward"]).astype(np.float32))
    os.makedirs(os.path.join(tmp, "data", "chunk-000"), exist_ok=True)
    pq.write_table(pa.table(data), os.path.join(tmp, V3_DATA.format(chunk_index=0, file_index=0)))
    os.makedirs(os.path.join(tmp, "meta", "episodes", "chunk-000"))
    pq.write_table(pa.Table.from_pylist(rows), os.path.join(tmp, "meta", "episodes", "chunk-000", "file-000.parquet"))
    pq.write_table(_tasks_table(pa, tasks), os.path.join(tmp, "meta", "tasks.parquet"))
    scalar = lambda dtype: {"dtype": dtype, "shape": [1], "names": None, "fps": fps}
    features = {
        IMAGE_KEY: {"dtype": "video", "shape": [shape[0], shape[1], 3], "names": ["height", "width", "channels"],
                    "info": {"video.height": shape[0], "video.width": shape[1], "video.codec": "h264",
                             "video.pix_fmt": "gbrp" if lossless else "yuv420p", "video.is_depth_map": False,
                             "video.fps": fps, "video.channels": 3, "has_audio": False}},
        "observation.state": {"dtype": "float32", "shape": [8], "names": NAMES, "fps": fps},
        "action": {"dtype": "float32", "shape": [8], "names": NAMES, "fps": fps},
        **({"next.reward": scalar("float32")} if has_reward else {}),
        "timestamp": scalar("float32"), "frame_index": scalar("int64"), "episode_index": scalar("int64"),
        "index": scalar("int64"), "task_index": scalar("int64")}
    info = {"codebase_version": "v3.0", "robot_type": robot_type, "total_episodes": len(rows), "total_frames": N,
            "total_tasks": len(tasks), "chunks_size": CHUNK, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200, "fps": fps, "splits": {"train": f"0:{len(rows)}"},
            "data_path": V3_DATA, "video_path": V3_VIDEO, "features": features}
    pixels = np.concatenate(img_stats)
    stats = {"observation.state": _stats(state), "action": _stats(action),
             IMAGE_KEY: {k: [[[v]] for v in vals] if k != "count" else vals for k, vals in _stats(pixels).items()}}
    with open(os.path.join(tmp, "meta", "info.json"), "w") as f:
      json.dump(info, f, indent=4)
    with open(os.path.join(tmp, "meta", "stats.json"), "w") as f:
      json.dump(stats, f, indent=4)
    os.rename(tmp, root)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return root


# ----------------------------------------------------------------------------------------------------
# Import


def _column(table, name: str, path: str) -> np.ndarray:
  if name not in table.column_names:
    raise ValueError(f"{path}: missing column {name!r} (has {table.column_names})")
  col = table.column(name).combine_chunks()
  import pyarrow as pa
  if pa.types.is_fixed_size_list(col.type):
    return col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), col.type.list_size)
  if pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
    return np.asarray(col.to_pylist())
  if pa.types.is_struct(col.type):  # HF datasets' Image: {bytes, path}
    return np.asarray([v["bytes"] for v in col.to_pylist()], dtype=object)
  return col.to_numpy(zero_copy_only=False)


def _ours(cols: dict, row: dict) -> dict:
  """The default transform: our export's [pose, gripper] state and [t, q, g] action."""
  state, action = np.asarray(cols["observation.state"], np.float32), np.asarray(cols["action"], np.float32)
  if state.shape[1:] != (8,) or action.shape[1:] != (8,):
    raise ValueError(f"observation.state {list(state.shape[1:])} / action {list(action.shape[1:])}: expected [8] "
                     f"each ({NAMES}); pass transform= to map another robot's state and action")
  out = {"image": cols["image"], "pose": state[:, :7], "gripper": state[:, 7], "action": action,
         "task": row["tasks"][0] if row.get("tasks") else row.get("task", "")}
  if "next.reward" in cols:
    out["reward"] = np.asarray(cols["next.reward"], np.float32)
  for k in ("source", "camera", "hand_eye", "meta"):
    if f"wmdagger/{k}" in row:
      v = json.loads(row[f"wmdagger/{k}"]) if k != "source" else row[f"wmdagger/{k}"]
      out[k] = np.asarray(v, np.float32) if k == "hand_eye" else v
  if out.get("meta") == {}:
    del out["meta"]
  return out


def _read_json(path: str):
  if not os.path.exists(path):
    raise FileNotFoundError(f"{path} does not exist (not a LeRobot dataset?)")
  with open(path) as f:
    if path.endswith(".jsonl"):
      return [json.loads(line) for line in f if line.strip()]
    return json.load(f)


def _episode_rows(root: str, info: dict, pq) -> list[dict]:
  version = str(info.get("codebase_version", ""))
  if version.startswith("v3"):
    d = os.path.join(root, "meta", "episodes")
    files = sorted(os.path.join(a, n) for a, _, ns in os.walk(d) for n in ns if n.endswith(".parquet"))
    if not files:
      raise FileNotFoundError(f"{d}: no episode parquet files")
    rows = [r for p in files for r in pq.read_table(p).to_pylist()]
  elif version.startswith("v2"):
    rows = _read_json(os.path.join(root, "meta", "episodes.jsonl"))
  else:
    raise ValueError(f"{root}/meta/info.json: codebase_version {version!r} is not read here (v2.x or v3.0)")
  return sorted(rows, key=lambda r: r["episode_index"])


def _frames_of(root, info, key, row, ts, version) -> np.ndarray:
  e, fps = int(row["episode_index"]), float(info["fps"])
  if version.startswith("v3"):
    rel = info["video_path"].format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                    file_index=row[f"videos/{key}/file_index"])
    t0 = float(row[f"videos/{key}/from_timestamp"])
  else:
    rel = info["video_path"].format(video_key=key, episode_chunk=e // info.get("chunks_size", CHUNK), episode_index=e)
    t0 = 0.0
  frames, _ = video.read_mp4(os.path.join(root, rel))
  idx = np.round((t0 + np.asarray(ts, np.float64)) * fps).astype(int)
  if idx.min() < 0 or idx.max() >= len(frames):
    raise ValueError(f"{os.path.join(root, rel)}: episode {e} needs frames {idx.min()}..{idx.max()}, the video has "
                     f"{len(frames)}")
  return frames[idx]


def iter_lerobot(root: str, *, image_key: str | None = None, transform: Callable[[dict, dict], dict] | None = None,
                 defaults: dict[str, Any] | None = None, min_length: int | None = None) -> Iterator[Episode]:
  """Yields the validated episodes of the LeRobot dataset at `root` (module docstring), one at a time.
  image_key: the camera feature (default: the only video/image feature); defaults fill fields the
  dataset and transform leave out (source, camera, hand_eye for a foreign dataset)."""
  _, pq = _pa()
  info = _read_json(os.path.join(root, "meta", "info.json"))
  version, feats = str(info.get("codebase_version", "")), info.get("features", {})
  cams = [k for k, f in feats.items() if f.get("dtype") in ("video", "image")]
  key = image_key or (cams[0] if len(cams) == 1 else None)
  if key not in cams:
    raise ValueError(f"{root}/meta/info.json: pass image_key= one of the camera features {cams}")
  rows, defaults, cache = _episode_rows(root, info, pq), dict(defaults or {}), {}
  tasks = {}
  if version.startswith("v2") and os.path.exists(os.path.join(root, "meta", "tasks.jsonl")):
    tasks = {t["task_index"]: t["task"] for t in _read_json(os.path.join(root, "meta", "tasks.jsonl"))}
  for row in rows:
    e = int(row["episode_index"])
    if version.startswith("v3"):
      rel = info["data_path"].format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
    else:
      rel = info["data_path"].format(episode_chunk=e // info.get("chunks_size", CHUNK), episode_index=e)
    path = os.path.join(root, rel)
    if path not in cache:
      cache.clear()  # one data file in memory at a time
      if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: data file of episode {e} does not exist")
      cache[path] = pq.read_table(path)
    table = cache[path]
    ep_col = _column(table, "episode_index", path)
    sel = np.flatnonzero(ep_col == e)
    if len(sel) == 0:
      raise ValueError(f"{path}: no frame of episode {e}")
    part = table.take(sel)
    cols = {n: _column(part, n, path) for n in part.column_names if n != key}
    order = np.argsort(cols["frame_index"], kind="stable")
    cols = {n: v[order] for n, v in cols.items()}
    if feats[key]["dtype"] == "video":
      cols["image"] = _frames_of(root, info, key, row, cols["timestamp"], version)
    else:
      import cv2
      raw = _column(part, key, path)[order]
      cols["image"] = np.stack([cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)[..., ::-1] for b in raw])
    if "tasks" not in row and tasks:
      row = {**row, "tasks": [tasks[int(cols["task_index"][0])]]}
    fields = (transform or _ours)(cols, row)
    yield validate_episode({**defaults, **fields}, name=f"{root}[{e}]", min_length=min_length)


def read_lerobot(root: str, **kw: Any) -> list[Episode]:
  """Every episode of iter_lerobot(root, **kw) in a list."""
  return list(iter_lerobot(root, **kw))
