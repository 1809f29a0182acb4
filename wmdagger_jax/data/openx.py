"""Open X-Embodiment (RLDS) datasets -> episodes, through a per-dataset `transform=` hook.

Real Open-X datasets differ in more than key names: actions are dicts of deltas (Bridge:
`world_vector`, `rotation_delta`, `open_gripper`), states hold Euler angles, grippers are booleans
or closedness. `read_openx(path, transform)` reads a TFDS folder (TFRecord shards as published, or
array_record) without TensorFlow, decodes each episode with tfds' numpy decoders and hands
`transform(steps, episode_metadata)` the list of step dicts (numpy values, images decoded); the
transform returns the episode's contract fields (data/episodes.py), any of source / camera /
hand_eye / meta it leaves out comes from `defaults`, and the result is validated.

`bridge_transform` is the worked layout: the Bridge V2 copy in Open-X, steps
  observation: image uint8 [480, 640, 3] (JPEG), state float32 [7] = [x, y, z, roll, pitch, yaw,
               gripper] (metres, radians, opening in [0, 1]), natural_language_instruction (text),
               natural_language_embedding float32 [512]
  action:      world_vector float32 [3] (metres), rotation_delta float32 [3] (radians),
               open_gripper bool, terminate_episode float32
  reward, is_first, is_last, is_terminal.
Conventions it assumes (stated, not recorded in the data): roll/pitch/yaw are extrinsic x-y-z
(R = Rz(yaw) Ry(pitch) Rx(roll), scipy's `from_euler("xyz")`), and the commanded target is
state + delta component-wise (position and Euler angles), which is how Octo/OpenVLA relabel Bridge
actions from consecutive states. As they do, the first step is dropped (its action is all zero).
Bridge's `image` is a fixed over-the-shoulder camera, not eye-in-hand: pass its camera and a
hand_eye that makes sense for your use in `defaults`.
"""

from __future__ import annotations

import os
from typing import Any, Callable, Iterator

import numpy as np

from wmdagger_jax.data import tfrecord
from wmdagger_jax.data.episodes import Episode, validate_episode

Transform = Callable[[list[dict], dict], dict]


def _open(path: str):
  import tensorflow_datasets as tfds
  if not os.path.exists(os.path.join(path, "dataset_info.json")):
    raise FileNotFoundError(f"{path} is not a TFDS dataset folder (no dataset_info.json)")
  try:
    return tfds.builder_from_directory(path)
  except Exception as e:  # tfds raises assorted types for a broken dataset_info.json
    raise ValueError(f"{path}: not a readable TFDS dataset ({type(e).__name__}: {e})") from None


def iter_raw_episodes(path: str, *, split: str = "train") -> Iterator[tuple[str, list[dict], dict]]:
  """(name, steps, episode_metadata) of every episode of the TFDS folder `path`, one at a time: steps a
  list of nested dicts of numpy values (images decoded, text as bytes). TFRecord shards are framed by
  data.tfrecord.read_tfrecord (checksums verified) and decoded by tfds' numpy Example parser; each
  shard's record count is checked against dataset_info.json."""
  builder = _open(path)
  if split not in builder.info.splits:
    raise ValueError(f"{path}: no split {split!r} (has {sorted(builder.info.splits)})")
  info = builder.info.splits[split]
  features = builder.info.features
  fmt = builder.info.file_format.value if builder.info.file_format is not None else "tfrecord"

  def unpack(name, ex):
    steps = ex.get("steps")
    if steps is None:
      raise ValueError(f"episode {name!r}: not an RLDS episode (keys {sorted(ex)}, expected 'steps')")
    return name, [steps[t] for t in range(len(steps))], dict(ex.get("episode_metadata", {}))

  if fmt == "tfrecord":
    for shard, (p, want) in enumerate(zip(info.filepaths, info.shard_lengths)):
      n = 0
      for n, record in enumerate(tfrecord.read_tfrecord(str(p)), start=1):
        yield unpack(f"{p}[{n - 1}]", features.deserialize_example_np(record))
      if n != want:
        raise ValueError(f"{p}: {n} records, dataset_info.json records {want} (truncated or altered shard)")
  elif fmt == "array_record":
    source = builder.as_data_source(split)
    for i in range(len(source)):
      yield unpack(f"{path}[{i}]", source[i])
  else:
    raise ValueError(f"{path}: file format {fmt!r} is not read here (tfrecord or array_record)")


def read_openx(path: str, transform: Transform, *, split: str = "train", defaults: dict[str, Any] | None = None,
               min_length: int | None = None) -> Iterator[Episode]:
  """Yields the validated episodes of the Open-X (RLDS) dataset folder `path`, each made by
  `transform(steps, episode_metadata)` (module docstring) and completed from `defaults`
  (source / camera / hand_eye / task / meta). ValueError names the episode when the transform fails
  or its result breaks the episode contract."""
  defaults = dict(defaults or {})
  for name, steps, md in iter_raw_episodes(path, split=split):
    try:
      fields = transform(steps, md)
    except (KeyError, IndexError, TypeError, ValueError) as e:
      keys = sorted(_flat_keys(steps[0])) if steps else []
      raise ValueError(f"episode {name!r}: transform {getattr(transform, '__name__', transform)!r} failed "
                       f"({type(e).__name__}: {e}); the steps have keys {keys}") from None
    ep = {**defaults, **fields}
    yield validate_episode(ep, name=name, min_length=min_length)


def _flat_keys(d: dict, prefix: str = "") -> list[str]:
  out = []
  for k, v in d.items():
    out += _flat_keys(v, f"{prefix}{k}/") if isinstance(v, dict) else [f"{prefix}{k}"]
  return out


def euler_xyz_to_quat(rpy: np.ndarray) -> np.ndarray:
  """Extrinsic x-y-z Euler angles [..., 3] (roll, pitch, yaw; radians; R = Rz Ry Rx) -> unit
  quaternions [..., 4] (w, x, y, z), float64."""
  r, p, y = (np.asarray(rpy, np.float64)[..., i] / 2 for i in range(3))
  cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
  return np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                   cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], -1)


def bridge_transform(image_size: tuple[int, int] | None = None, *, drop_first: bool = True) -> Transform:
  """The transform of the Bridge V2 step layout (module docstring). image_size: (H, W) to resize the
  frames to (cv2.INTER_AREA), None keeps 480 x 640. drop_first: drop step 0 (all-zero action)."""

  def bridge(steps: list[dict], metadata: dict) -> dict:
    if drop_first and len(steps) > 1:
      steps = steps[1:]
    obs = [s["observation"] for s in steps]
    act = [s["action"] for s in steps]
    frames = np.stack([np.asarray(o["image"], np.uint8) for o in obs])
    if image_size is not None:
      import cv2
      frames = np.stack([cv2.resize(f, (image_size[1], image_size[0]), interpolation=cv2.INTER_AREA) for f in frames])
    state = np.stack([np.asarray(o["state"], np.float64) for o in obs])
    if state.shape[1:] != (7,):
      raise ValueError(f"observation/state: expected [x, y, z, roll, pitch, yaw, gripper] (7,), got {state.shape[1:]}")
    world = np.stack([np.asarray(a["world_vector"], np.float64) for a in act])
    rot = np.stack([np.asarray(a["rotation_delta"], np.float64) for a in act])
    open_ = np.array([bool(a["open_gripper"]) for a in act], np.float32)
    pose = np.concatenate([state[:, :3], euler_xyz_to_quat(state[:, 3:6])], -1).astype(np.float32)
    target = np.concatenate([state[:, :3] + world, euler_xyz_to_quat(state[:, 3:6] + rot)], -1)
    text = obs[0]["natural_language_instruction"]
    return {"image": frames, "pose": pose, "gripper": np.clip(state[:, 6], 0, 1).astype(np.float32),
            "action": np.concatenate([target, open_[:, None]], -1).astype(np.float32),
            "task": text.decode("utf-8") if isinstance(text, bytes) else str(text),
            "reward": np.array([float(s.get("reward", 0.0)) for s in steps], np.float32),
            "meta": {"openx_layout": "bridge", "dropped_first_step": bool(drop_first)}}

  return bridge
