"""Malformed datasets on disk: each gives one clear ValueError and leaves every file untouched."""

import os

import numpy as np
import pytest

from wmdagger_jax.data import rlds

tfds = pytest.importorskip("tensorflow_datasets")
from test_rlds import oxe_example, oxe_features, tree_hashes, write_raw  # noqa: E402

DEFAULTS = None  # set per test from the episode


def ours(d, ep, **kw):
  """Our writer with validation off (the only way to put a bad episode in our layout)."""
  rlds._write_tfds_dir(d, [ep], split="train", round_index=0, validate=False, **kw)
  return d


def mutate(field, fn):
  def make(ep):
    ep = dict(ep)
    ep[field] = fn(np.array(ep[field], copy=True))
    return ep
  return make


def set_at(idx, value):
  def fn(x):
    x[idx] = value
    return x
  return fn


# name -> (builder(d, ep) -> path to read, read kwargs, regex the error must match)
CASES = {
    "nan_action": (lambda d, ep: ours(d, mutate("action", set_at((2, 1), np.nan))(ep)), {},
                   r"field 'action' at step 2: expected finite"),
    "inf_pose": (lambda d, ep: ours(d, mutate("pose", set_at((4, 0), np.inf))(ep)), {},
                 r"field 'pose' at step 4: expected finite"),
    "non_unit_quaternion": (lambda d, ep: ours(d, mutate("pose", set_at((3, slice(3, 7)), [1.0, 0.5, 0, 0]))(ep)),
                            {}, r"field 'pose' at step 3: expected a unit quaternion"),
    "gripper_out_of_range": (lambda d, ep: ours(d, mutate("gripper", set_at(1, 1.5))(ep)), {},
                             r"field 'gripper' at step 1: expected a gripper opening in \[0, 1\], got 1.5"),
    "action_gripper_negative": (lambda d, ep: ours(d, mutate("action", set_at((0, 7), -0.2))(ep)), {},
                                r"field 'action' at step 0: expected a gripper opening"),
    "empty_episode": (lambda d, ep: ours(d, {**ep, **{k: ep[k][:0] for k in ("image", "pose", "gripper", "action")},
                                             "sim_state": {k: v[:0] for k, v in ep["sim_state"].items()}}), {},
                      r"field 'steps': expected at least 1 step, got an empty episode"),
    "sim_state_length_mismatch": (lambda d, ep: ours(d, {**ep, "sim_state": {"qpos": np.zeros((6, 2), np.float32)}}),
                                  {}, r"field 'sim_state.qpos': expected a leading time axis of length 5"),
    "unknown_source": (lambda d, ep: ours(d, {**ep, "source": "robot"}), {},
                       r"field 'source': expected one of \('expert', 'play', 'virtual'\), got 'robot'"),
    "camera_size_mismatch": (lambda d, ep: ours(d, {**ep, "camera": {**ep["camera"], "height": 16}}), {},
                             r"field 'camera': expected the image size 8x6, got 16x6"),
    "camera_missing_field": (lambda d, ep: ours(d, {**ep, "camera": {"model": "pinhole"}}), {},
                             r"field 'camera': camera description lacks 'K'"),
    "non_rigid_hand_eye": (lambda d, ep: ours(d, {**ep, "hand_eye": 2 * np.eye(4, dtype=np.float32)}), {},
                           r"field 'hand_eye': expected a rigid transform"),
    "missing_key": (lambda d, ep: write_raw(d, oxe_features(), [oxe_example(ep)]),
                    {"key_map": {"wrist_image": "image"}}, r"field 'pose': missing from the steps"),
    "wrong_dtype": (lambda d, ep: write_raw(d, oxe_features(state_dtype=np.int32), [oxe_example(ep, state_dtype=np.int32)]),
                    {"key_map": {"wrist_image": "image", "state": "pose"}},
                    r"field 'pose': expected dtype float32, got int32"),
    "image_size_mismatch_in_episode": (
        lambda d, ep: write_raw(d, oxe_features(image_shape=(None, None, 3)), [oxe_example(
            ep, images=[im if t != 3 else np.zeros((10, 6, 3), np.uint8) for t, im in enumerate(ep["image"])])]),
        {"key_map": {"wrist_image": "image", "state": "pose"}},
        r"field 'image' at step 3: expected shape \[8, 6, 3\] as step 0, got \[10, 6, 3\]"),
    "is_last_in_the_middle": (
        lambda d, ep: write_raw(d, oxe_features(), [oxe_example(ep, is_last=[False, True, False, False, True])]),
        {"key_map": {"wrist_image": "image", "state": "pose"}}, r"field 'is_first/is_last' at step 1"),
    "missing_metadata": (lambda d, ep: write_raw(d, oxe_features(), [oxe_example(ep)]),
                         {"key_map": {"wrist_image": "image", "state": "pose"}},
                         r"field 'task': missing from episode_metadata"),
}


def _defaults(ep):
  return {"source": "expert", "camera": ep["camera"], "hand_eye": ep["hand_eye"]}


@pytest.mark.parametrize("case", sorted(CASES))
def test_malformed_dataset(tmp_path, make_episode, case):
  build, kwargs, pattern = CASES[case]
  ep = make_episode(np.random.default_rng(1), 5)
  d = build(str(tmp_path / "ds"), ep)
  kwargs = dict(kwargs)
  if "key_map" in kwargs and case != "missing_metadata":
    kwargs.update(defaults=_defaults(ep), key_map={**kwargs["key_map"], "language_instruction": "task"})
  before = tree_hashes(str(tmp_path))
  with pytest.raises(ValueError, match=pattern) as err:
    rlds.read_episodes(d, **kwargs)
  assert str(tmp_path / "ds") in str(err.value)  # names the dataset episode
  assert tree_hashes(str(tmp_path)) == before


def _valid_round(tmp_path, make_episode):
  eps = [make_episode(np.random.default_rng(i), 4) for i in range(3)]
  root = str(tmp_path / "ds")
  rlds.write_episodes(root, eps, max_episodes_per_shard=1)
  return root, os.path.join(root, "round_000")


def test_truncated_shard(tmp_path, make_episode):
  root, r0 = _valid_round(tmp_path, make_episode)
  shard = os.path.join(r0, "wmdagger_episodes-train.array_record-00001")
  with open(shard, "rb+") as f:
    f.truncate(os.path.getsize(shard) // 2)
  before = tree_hashes(str(tmp_path))
  with pytest.raises(ValueError, match=r"array_record-00001: \d+ bytes, expected \d+ \(truncated"):
    rlds.read_episodes(root)
  assert tree_hashes(str(tmp_path)) == before


def test_truncated_shard_of_a_foreign_dataset(tmp_path, make_episode):
  """Without our marker the damage surfaces when the record is read: still one ValueError."""
  eps = [make_episode(np.random.default_rng(i), 4) for i in range(2)]
  d = write_raw(str(tmp_path / "oxe"), oxe_features(), [oxe_example(ep) for ep in eps])
  shard = [n for n in os.listdir(d) if "array_record" in n][0]
  with open(os.path.join(d, shard), "rb+") as f:
    f.truncate(os.path.getsize(os.path.join(d, shard)) - 40)
  before = tree_hashes(str(tmp_path))
  with pytest.raises(ValueError, match=str(tmp_path)):
    rlds.read_episodes(d, key_map={"wrist_image": "image", "state": "pose", "language_instruction": "task"},
                       defaults=_defaults(eps[0]))
  assert tree_hashes(str(tmp_path)) == before


def test_altered_shard_detected_by_sha256(tmp_path, make_episode):
  root, r0 = _valid_round(tmp_path, make_episode)
  shard = os.path.join(r0, "wmdagger_episodes-train.array_record-00000")
  data = bytearray(open(shard, "rb").read())
  data[len(data) // 2] ^= 0xFF
  open(shard, "wb").write(bytes(data))
  before = tree_hashes(str(tmp_path))
  with pytest.raises(ValueError, match="sha256 differs"):
    rlds.read_episodes(root, verify="sha256")
  assert tree_hashes(str(tmp_path)) == before


def test_min_length_names_episode(tmp_path, make_episode):
  root, r0 = _valid_round(tmp_path, make_episode)
  with pytest.raises(ValueError, match=r"round_000\[0\]'.*expected at least 6 steps, got T = 4"):
    rlds.read_episodes(root, min_length=6)


def test_missing_dataset(tmp_path):
  with pytest.raises(FileNotFoundError):
    rlds.read_episodes(str(tmp_path / "nope"))
