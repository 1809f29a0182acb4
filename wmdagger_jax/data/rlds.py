"""RLDS episodes on disk: TFDS `array_record` folders, written and read without TensorFlow.

Layout of a dataset at `path` (one TFDS dataset folder per aggregation round):

  path/
    round_000/                 a complete TFDS dataset: dataset_info.json, features.json,
      wmdagger_complete.json   wmdagger_episodes-train.array_record-0000k shards, and this marker
    round_001/                 appended later; round_000 is never opened for writing again
    .tmp-round_002-<hex>/      a writer in progress (or killed): never read

Each round is written into a hidden temporary folder beside the others, its files are fsync'ed,
the completion marker (every file's size and sha256) is written last, and the folder is renamed
into place (atomic on POSIX). A killed writer therefore leaves only a `.tmp-*` folder, which
readers skip (with a warning); a round folder without its marker, or whose files differ in size
from the marker, is refused. Appending never rewrites a byte of an earlier round (unlike
`SequentialWriter(overwrite=False)`, which rewrites dataset_info.json in place). Any round opens
alone with `tfds.builder_from_directory(path/round_k).as_data_source("train")`, and all of them
together with `tfds.builder_from_directories([...])`.

RLDS keys: steps/{observation/{image (PNG), pose [7], gripper}, action [8], reward, discount,
is_first, is_last, is_terminal}; episode_metadata/{task, source, camera (JSON), hand_eye [4, 4],
meta (JSON), has_reward, sim_state/{name: [T, ...]}}. is_terminal is True on the last step of
episodes whose meta says success=True. tensorflow_datasets is imported inside the functions only.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import os
import shutil
import uuid
from typing import Any, Iterable, Iterator

import numpy as np

from wmdagger_jax.data.episodes import Episode, validate_episode

MARKER = "wmdagger_complete.json"
DATASET_NAME = "wmdagger_episodes"
FORMAT_VERSION = 1
log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------------------------------
# Layout


def _read_marker(d: str) -> dict | None:
  p = os.path.join(d, MARKER)
  if not os.path.exists(p):
    return None
  try:
    with open(p) as f:
      return json.load(f)
  except (OSError, json.JSONDecodeError) as e:
    raise ValueError(f"{p}: unreadable completion marker ({e})") from None


def verify_round(d: str, *, verify: str = "size") -> dict:
  """Checks a round folder against its completion marker; returns the marker.

  verify: "size" (every listed file exists with the recorded size) or "sha256" (and its hash).
  Raises ValueError naming the folder or file when the round is incomplete or altered."""
  marker = _read_marker(d)
  if marker is None:
    raise ValueError(f"{d}: incomplete dataset round (no {MARKER}; a writer was killed or is running)")
  for name, rec in marker.get("files", {}).items():
    p = os.path.join(d, name)
    if not os.path.exists(p):
      raise ValueError(f"{p}: listed in {MARKER} but missing")
    size = os.path.getsize(p)
    if size != rec["size"]:
      raise ValueError(f"{p}: {size} bytes, expected {rec['size']} (truncated or altered shard)")
    if verify == "sha256" and _sha256(p) != rec["sha256"]:
      raise ValueError(f"{p}: sha256 differs from {MARKER} (altered file)")
  return marker


def list_rounds(path: str) -> list[str]:
  """The complete round folders of a dataset root, in append order. Warns about `.tmp-*` leftovers
  of killed writers; raises ValueError for a visible round folder without its marker."""
  if not os.path.isdir(path):
    raise FileNotFoundError(f"dataset {path!r} does not exist")
  rounds = []
  for name in sorted(os.listdir(path)):
    d = os.path.join(path, name)
    if not os.path.isdir(d):
      continue
    if name.startswith(".tmp-"):
      log.warning("%s: skipping an incomplete round (killed or running writer)", d)
      continue
    if name.startswith("."):
      continue
    marker = _read_marker(d)
    if marker is None:
      raise ValueError(f"{d}: incomplete dataset round (no {MARKER})")
    rounds.append((int(marker["round_index"]), d))
  return [d for _, d in sorted(rounds)]


def _sha256(p: str) -> str:
  h = hashlib.sha256()
  with open(p, "rb") as f:
    for block in iter(lambda: f.read(1 << 20), b""):
      h.update(block)
  return h.hexdigest()


def _fsync_dir(d: str) -> None:
  fd = os.open(d, os.O_RDONLY)
  try:
    os.fsync(fd)
  finally:
    os.close(fd)


# ----------------------------------------------------------------------------------------------------
# Writing


def _sim_spec(ep: Episode):
  ss = ep.get("sim_state")
  return None if ss is None else {k: (np.asarray(v).dtype, np.shape(v)[1:]) for k, v in ss.items()}


def _check_like_first(i: int, ep: Episode, ep0: Episode) -> None:
  """One image size and one sim_state spec per round: episode i must match episode 0."""
  H, W = ep0["image"].shape[1:3]
  if ep["image"].shape[1:3] != (H, W):
    raise ValueError(f"episode {i}: field 'image': expected {H}x{W} images as episode 0 (one image size "
                     f"per round), got {ep['image'].shape[1]}x{ep['image'].shape[2]}")
  if _sim_spec(ep) != _sim_spec(ep0):
    raise ValueError(f"episode {i}: field 'sim_state': expected the keys, dtypes and shapes of episode 0 "
                     f"({_sim_spec(ep0)}), got {_sim_spec(ep)}")


def _features(ep0: Episode):
  """The TFDS FeaturesDict of one round (image size and sim_state spec of its first episode)."""
  import tensorflow_datasets as tfds
  tf_ = tfds.features
  H, W = ep0["image"].shape[1:3]
  ss0 = ep0.get("sim_state")
  meta = {
      "task": tf_.Text(), "source": tf_.Text(), "camera": tf_.Text(), "meta": tf_.Text(),
      "hand_eye": tf_.Tensor(shape=(4, 4), dtype=np.float32), "has_reward": tf_.Scalar(dtype=np.bool_),
  }
  if ss0:
    meta["sim_state"] = tf_.FeaturesDict({
        # BYTES: tf.train.Example floats are float32; raw bytes keep float64 simulator state exact.
        k: tf_.Tensor(shape=(None,) + tuple(np.shape(v)[1:]), dtype=np.asarray(v).dtype,
                      encoding=tf_.Encoding.BYTES) for k, v in ss0.items()})
  return tf_.FeaturesDict({
      "steps": tf_.Dataset({
          "observation": tf_.FeaturesDict({
              "image": tf_.Image(shape=(H, W, 3), dtype=np.uint8, encoding_format="png"),
              "pose": tf_.Tensor(shape=(7,), dtype=np.float32),
              "gripper": tf_.Scalar(dtype=np.float32),
          }),
          "action": tf_.Tensor(shape=(8,), dtype=np.float32),
          "reward": tf_.Scalar(dtype=np.float32),
          "discount": tf_.Scalar(dtype=np.float32),
          "is_first": tf_.Scalar(dtype=np.bool_),
          "is_last": tf_.Scalar(dtype=np.bool_),
          "is_terminal": tf_.Scalar(dtype=np.bool_),
      }),
      "episode_metadata": tf_.FeaturesDict(meta),
  })


def _encode_png(rgb: np.ndarray) -> bytes:
  import cv2
  ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))  # PNG holds RGB
  if not ok:
    raise ValueError("PNG encoding failed")
  return buf.tobytes()


def _to_example(ep: Episode) -> dict:
  T = ep["image"].shape[0]
  meta = ep.get("meta", {})
  reward = np.asarray(ep.get("reward", np.zeros(T, np.float32)), np.float32)
  steps = [{
      "observation": {"image": _encode_png(ep["image"][t]), "pose": ep["pose"][t], "gripper": ep["gripper"][t]},
      "action": ep["action"][t], "reward": reward[t], "discount": np.float32(1.0),
      "is_first": t == 0, "is_last": t == T - 1,
      "is_terminal": bool(t == T - 1 and meta.get("success") is True),
  } for t in range(T)]
  md = {"task": ep["task"], "source": ep["source"], "camera": json.dumps(ep["camera"], sort_keys=True),
        "meta": json.dumps(meta, sort_keys=True), "hand_eye": np.asarray(ep["hand_eye"], np.float32),
        "has_reward": "reward" in ep}
  if ep.get("sim_state"):
    md["sim_state"] = {k: np.asarray(v) for k, v in ep["sim_state"].items()}
  return {"steps": steps, "episode_metadata": md}


def _as_numpy(ep: Episode) -> Episode:
  """jax arrays (DESIGN allows them in memory) -> numpy, once, before encoding."""
  out = {k: (np.asarray(v) if hasattr(v, "__array__") and not isinstance(v, np.ndarray) else v) for k, v in ep.items()}
  if isinstance(ep.get("sim_state"), dict):
    out["sim_state"] = {k: np.asarray(v) for k, v in ep["sim_state"].items()}
  return out


def _write_tfds_dir(d: str, episodes: Iterable[Episode], *, split: str, round_index: int,
                    max_episodes_per_shard: int = 16, validate: bool = True) -> None:
  """Writes a complete TFDS folder `d` (must not exist) with the marker last, one episode in memory at
  a time (episodes may be a generator). `validate=False` is for tests that need malformed datasets on
  disk. Raises ValueError for no episode or an invalid one (the caller removes the folder)."""
  import tensorflow_datasets as tfds
  it = iter(episodes)
  first = next(it, None)
  if first is None:
    raise ValueError("a dataset round needs at least one episode")
  first = _as_numpy(first)
  if validate:
    validate_episode(first, name="0")
  os.makedirs(d)
  info = tfds.core.DatasetInfo(
      builder=tfds.core.DatasetIdentity(name=DATASET_NAME, version="1.0.0", data_dir=d, module_name=""),
      description="WM-DAgger RLDS episodes (eye-in-hand image, end-effector pose, gripper, action).",
      features=_features(first))
  writer = tfds.core.SequentialWriter(ds_info=info, max_examples_per_shard=max_episodes_per_shard,
                                      file_format="array_record")
  writer.initialize_splits([split])
  n = 0
  for i, ep in enumerate(itertools.chain([first], it)):
    ep = first if i == 0 else _as_numpy(ep)
    if validate and i > 0:
      validate_episode(ep, name=f"{i}")
    _check_like_first(i, ep, first)
    writer.add_examples({split: [_to_example(ep)]})
    n += 1
  writer.close_all()
  seal_round(d, round_index=round_index, split=split, num_episodes=n)


def seal_round(d: str, *, round_index: int, split: str | None, num_episodes: int | None,
               split_episodes: dict[str, int] | None = None) -> None:
  """fsyncs every file of the folder `d`, then writes the completion marker (sizes, sha256, and the
  episodes written: num_episodes of `split`, or split_episodes {split: count}) last; readers compare
  the episodes they read with it."""
  files = {}
  for name in sorted(os.listdir(d)):
    p = os.path.join(d, name)
    with open(p, "rb+") as f:
      os.fsync(f.fileno())
    files[name] = {"size": os.path.getsize(p), "sha256": _sha256(p)}
  marker = {"format": FORMAT_VERSION, "round_index": round_index, "split": split,
            "num_episodes": num_episodes, "files": files}
  if split_episodes is not None:
    marker["split_episodes"] = dict(split_episodes)
  with open(os.path.join(d, MARKER), "w") as f:
    json.dump(marker, f, indent=1, sort_keys=True)
    f.flush()
    os.fsync(f.fileno())
  _fsync_dir(d)


def _commit_round(path: str, episodes: list[Episode], *, split: str, round_name: str | None,
                  round_index: int, **kw) -> str:
  name = round_name or f"round_{round_index:03d}"
  if not name or "/" in name or name.startswith("."):
    raise ValueError(f"round_name must be a plain folder name not starting with '.', got {name!r}")
  final = os.path.join(path, name)
  if os.path.exists(final):
    raise FileExistsError(f"{final} exists: a round is never overwritten (pick another round_name)")
  tmp = os.path.join(path, f".tmp-{name}-{uuid.uuid4().hex[:8]}")
  try:
    _write_tfds_dir(tmp, episodes, split=split, round_index=round_index, **kw)
    os.rename(tmp, final)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  _fsync_dir(path)
  return final


def write_episodes(path: str, episodes: Iterable[Episode], *, split: str = "train",
                   round_name: str | None = None, max_episodes_per_shard: int = 16) -> str:
  """Creates the dataset `path` with its first round; returns the round folder.

  Episodes are consumed one at a time (a generator keeps memory at one episode) and validated as
  they come (ValueError names the episode index and field; nothing is left behind). Raises
  FileExistsError if `path` already holds a dataset (use append_episodes)."""
  if os.path.isdir(path) and (os.path.exists(os.path.join(path, "dataset_info.json"))
                              or any(not n.startswith(".") for n in os.listdir(path))):
    raise FileExistsError(f"{path} is not empty; use append_episodes to add a round")
  created = not os.path.isdir(path)
  os.makedirs(path, exist_ok=True)
  try:
    return _commit_round(path, episodes, split=split, round_name=round_name, round_index=0,
                         max_episodes_per_shard=max_episodes_per_shard)
  except BaseException:
    if created and not os.listdir(path):
      os.rmdir(path)  # leave nothing behind that this call made
    raise


def append_episodes(path: str, episodes: Iterable[Episode], *, split: str = "train",
                    round_name: str | None = None, max_episodes_per_shard: int = 16) -> str:
  """Adds a new round (new folder) to an existing dataset; earlier rounds are not opened for
  writing. Images must have the size of the first round's. Episodes are consumed one at a time.
  Returns the new round folder."""
  rounds = list_rounds(path)
  if not rounds:
    raise FileNotFoundError(f"{path} holds no complete round; use write_episodes")
  import tensorflow_datasets as tfds
  check_feature_classes(rounds[0])
  shape = tuple(tfds.builder_from_directory(rounds[0]).info.features["steps"]["observation"]["image"].shape)

  def checked():
    for i, ep in enumerate(episodes):
      if tuple(np.shape(ep["image"])[1:]) != shape:
        raise ValueError(f"episode {i}: field 'image': expected {shape} images as {rounds[0]}, "
                         f"got {tuple(np.shape(ep['image'])[1:])}")
      yield ep

  index = 1 + max(int(_read_marker(d)["round_index"]) for d in rounds)
  return _commit_round(path, checked(), split=split, round_name=round_name, round_index=index,
                       max_episodes_per_shard=max_episodes_per_shard)


# ----------------------------------------------------------------------------------------------------
# Reading


def _decode_png(b: bytes, name: str, step: int) -> np.ndarray:
  import cv2
  img = cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_UNCHANGED)
  if img is None:
    raise ValueError(f"episode {name!r}: field 'image' at step {step}: undecodable image bytes")
  if img.ndim != 3 or img.shape[2] != 3:
    raise ValueError(f"episode {name!r}: field 'image' at step {step}: expected an RGB image, got shape "
                     f"{list(img.shape)}")
  if img.dtype != np.uint8:
    raise ValueError(f"episode {name!r}: field 'image' at step {step}: expected dtype uint8, got {img.dtype}")
  return img[..., ::-1]


def _decoders(features) -> dict:
  """SkipDecoding for every Image feature in observation (we decode PNG bytes with OpenCV)."""
  import tensorflow_datasets as tfds
  obs = features["steps"].feature["observation"]
  return {"steps": {"observation": {k: tfds.decode.SkipDecoding() for k, f in obs.items()
                                    if isinstance(f, tfds.features.Image)}}}


def _text(x) -> str:
  return x.decode("utf-8") if isinstance(x, bytes) else str(x)


def _to_episode(ex: dict, name: str, key_map: dict, defaults: dict) -> Episode:
  steps = ex["steps"]
  T = len(steps)
  if T == 0:
    raise ValueError(f"episode {name!r}: field 'steps': expected at least 1 step, got an empty episode")
  rows = [steps[t] for t in range(T)]
  cols: dict[str, list] = {}
  for t, st in enumerate(rows):
    flat = dict(st.get("observation", {}))
    flat.update({k: v for k, v in st.items() if k != "observation"})
    for k, v in flat.items():
      cols.setdefault(key_map.get(k, k), []).append(v)
    if bool(st.get("is_first", t == 0)) != (t == 0) or bool(st.get("is_last", t == T - 1)) != (t == T - 1):
      raise ValueError(f"episode {name!r}: field 'is_first/is_last' at step {t}: expected is_first only at "
                       f"step 0 and is_last only at step {T - 1}")
  ep: Episode = {}
  for field in ("image", "pose", "gripper", "action"):
    if field not in cols:
      raise ValueError(f"episode {name!r}: field {field!r}: missing from the steps (have {sorted(cols)}; "
                       "map other names with key_map, e.g. {'wrist_image': 'image'})")
  imgs = [_decode_png(b, name, t) if isinstance(b, bytes) else np.asarray(b) for t, b in enumerate(cols["image"])]
  for t, im in enumerate(imgs):
    if im.shape != imgs[0].shape:
      raise ValueError(f"episode {name!r}: field 'image' at step {t}: expected shape {list(imgs[0].shape)} "
                       f"as step 0, got {list(im.shape)}")
  ep["image"] = np.stack(imgs)
  for field in ("pose", "gripper", "action"):
    vals = [np.asarray(v) for v in cols[field]]
    for t, v in enumerate(vals):
      if v.shape != vals[0].shape or v.dtype != vals[0].dtype:
        raise ValueError(f"episode {name!r}: field {field!r} at step {t}: expected {vals[0].dtype} "
                         f"{list(vals[0].shape)} as step 0, got {v.dtype} {list(v.shape)}")
    ep[field] = np.stack(vals)
  md = {key_map.get(k, k): v for k, v in ex.get("episode_metadata", {}).items()}
  if "task" in cols and "task" not in md:  # per-step instruction (Open X-Embodiment)
    md["task"] = cols["task"][0]
  for k, v in defaults.items():
    md.setdefault(k, v)
  for field in ("task", "source", "camera", "hand_eye"):
    if field not in md:
      raise ValueError(f"episode {name!r}: field {field!r}: missing from episode_metadata (have {sorted(md)}; "
                       "pass defaults= or key_map=)")
  ep["task"], ep["source"] = _text(md["task"]), _text(md["source"])
  for field in ("camera", "meta"):
    if field in md and not isinstance(md[field], dict):
      try:
        md[field] = json.loads(_text(md[field]))
      except json.JSONDecodeError as e:
        raise ValueError(f"episode {name!r}: field {field!r}: expected JSON text, got {e}") from None
  ep["camera"] = md["camera"]
  ep["hand_eye"] = np.asarray(md["hand_eye"])
  if md.get("sim_state"):
    ep["sim_state"] = {k: np.asarray(v) for k, v in md["sim_state"].items()}
  if md.get("meta"):
    ep["meta"] = md["meta"]
  if bool(md.get("has_reward", False)):
    ep["reward"] = np.stack([np.asarray(v) for v in cols["reward"]])
  return ep


TFDS_FEATURE_PREFIX = "tensorflow_datasets."


def check_feature_classes(d: str) -> None:
  """ValueError when d/features.json names a feature class outside TFDS's own package.

  TFDS imports the module of every `pythonClassName` (and legacy `type`) it finds there with
  importlib, so a dataset could make a reader import any module on sys.path (a planted file runs at
  read time); only `tensorflow_datasets.*` classes are let through to TFDS."""
  p = os.path.join(d, "features.json")
  if not os.path.exists(p):
    return
  try:
    with open(p) as f:
      spec = json.load(f)
  except (OSError, ValueError) as e:
    raise ValueError(f"{p}: unreadable features spec ({e})") from None
  bad: list[str] = []

  def walk(o):
    if isinstance(o, dict):
      for k, v in o.items():
        if k in ("pythonClassName", "type") and isinstance(v, str) and "." in v \
            and not v.startswith(TFDS_FEATURE_PREFIX):
          bad.append(v)
        walk(v)
    elif isinstance(o, list):
      for v in o:
        walk(v)
  walk(spec)
  if bad:
    raise ValueError(f"{p}: feature classes outside TFDS's own ({', '.join(sorted(set(bad))[:5])}); reading "
                     f"it would import their modules, so it is refused (only {TFDS_FEATURE_PREFIX}* classes "
                     f"are read)")


def _open_dir(d: str, split: str):
  """The tfds data source of `split` in the folder d, or None when d lacks that split."""
  import tensorflow_datasets as tfds
  check_feature_classes(d)
  try:
    builder = tfds.builder_from_directory(d)
  except Exception as e:  # tfds raises assorted types for a broken dataset_info.json
    raise ValueError(f"{d}: not a readable TFDS dataset ({type(e).__name__}: {e})") from None
  if split not in builder.info.splits:
    return None
  fmt = builder.info.file_format.value if builder.info.file_format is not None else "tfrecord"  # tfds' default
  if fmt != "array_record":
    raise ValueError(f"{d}: shards are {fmt}, which tfds reads only with TensorFlow; "
                     "convert it first with data.tfrecord.convert_tfrecord_dataset(src, dst)")
  try:
    source = builder.as_data_source(split, decoders=_decoders(builder.info.features))
    n = len(source)
  except Exception as e:
    raise ValueError(f"{d}: cannot open split {split!r} ({type(e).__name__}: {e})") from None
  marker = _read_marker(d) or {}
  recorded = (marker.get("split_episodes") or {}).get(split)
  if recorded is None and marker.get("split") == split:
    recorded = marker.get("num_episodes")
  if recorded is not None and n != recorded:
    raise ValueError(f"{d}: split {split!r} reads as {n} episodes, but its writer recorded {recorded} in {MARKER} "
                     f"(dataset_info.json's shardLengths were altered or the shards damaged)")
  return source


def iter_episodes(path: str, *, split: str = "train", key_map: dict[str, str] | None = None,
                  defaults: dict[str, Any] | None = None, min_length: int | None = None,
                  verify: str = "size") -> Iterator[Episode]:
  """Yields the validated episodes of read_episodes one at a time (the layout, markers and splits
  are checked before the first one)."""
  key_map, defaults = dict(key_map or {}), dict(defaults or {})
  if not os.path.exists(path):
    raise FileNotFoundError(f"dataset {path!r} does not exist")
  if os.path.exists(os.path.join(path, "dataset_info.json")):
    if os.path.basename(os.path.normpath(path)).startswith(".tmp-"):
      raise ValueError(f"{path}: incomplete dataset round (a writer was killed or is running)")
    if _read_marker(path) is not None:
      verify_round(path, verify=verify)
    dirs = [path]
  else:
    dirs = list_rounds(path)
    for d in dirs:
      verify_round(d, verify=verify)
    if not dirs:
      raise ValueError(f"{path}: no complete dataset round")
  sources = [(d, src) for d in dirs if (src := _open_dir(d, split)) is not None]
  if not sources:
    raise ValueError(f"{path}: no round has split {split!r}")

  def gen():
    for d, source in sources:
      for i in range(len(source)):
        name = f"{d}[{i}]"
        try:
          ex = source[i]
        except Exception as e:
          raise ValueError(f"episode {name!r}: unreadable record ({type(e).__name__}: {e})") from None
        yield validate_episode(_to_episode(ex, name, key_map, defaults), name=name, min_length=min_length)
  return gen()


def read_episodes(path: str, *, split: str = "train", key_map: dict[str, str] | None = None,
                  defaults: dict[str, Any] | None = None, min_length: int | None = None,
                  verify: str = "size") -> list[Episode]:
  """Reads every complete round of the dataset at `path` (or one TFDS folder, ours or another
  RLDS dataset in array_record format) and validates each episode.

  key_map renames step/observation/metadata keys to the contract's ({'wrist_image': 'image',
  'state': 'pose', 'language_instruction': 'task'}); defaults fill metadata a foreign dataset lacks
  (source, camera, hand_eye). Values are not converted: a float64 'state' fails validation.
  Rounds lacking `split` are skipped; none having it raises ValueError. verify="sha256" also
  hashes every shard against the marker. Never writes to disk."""
  return list(iter_episodes(path, split=split, key_map=key_map, defaults=defaults, min_length=min_length,
                            verify=verify))
