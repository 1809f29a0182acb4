"""Open-X import through transform=, on a fixture of Bridge V2's exact Open-X step layout."""

import os

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from wmdagger_jax.data import openx

tfds = pytest.importorskip("tensorflow_datasets")
pytest.importorskip("google_crc32c")
from episode_factory import random_episode  # noqa: E402
from test_rlds import write_raw  # noqa: E402
from test_tfrecord import to_tfrecord_dataset  # noqa: E402

H, W = 480, 640  # Bridge's image size in Open-X


def bridge_features():
  """The features of Open-X's `bridge` (steps only; no episode_metadata)."""
  f = tfds.features
  return {"steps": f.Dataset({
      "action": f.FeaturesDict({
          "open_gripper": f.Scalar(dtype=np.bool_), "rotation_delta": f.Tensor(shape=(3,), dtype=np.float32),
          "terminate_episode": f.Scalar(dtype=np.float32), "world_vector": f.Tensor(shape=(3,), dtype=np.float32)}),
      "is_first": f.Scalar(dtype=np.bool_), "is_last": f.Scalar(dtype=np.bool_), "is_terminal": f.Scalar(dtype=np.bool_),
      "observation": f.FeaturesDict({
          "image": f.Image(shape=(H, W, 3), dtype=np.uint8, encoding_format="jpeg"),
          "natural_language_embedding": f.Tensor(shape=(512,), dtype=np.float32),
          "natural_language_instruction": f.Text(), "state": f.Tensor(shape=(7,), dtype=np.float32)}),
      "reward": f.Scalar(dtype=np.float32)})}


def bridge_episode(rng, T):
  """Raw steps of one episode (images as JPEG bytes) and the arrays they were made from."""
  state = np.concatenate([rng.uniform(0.1, 0.4, (T, 3)), rng.uniform(-0.5, 0.5, (T, 3)), rng.uniform(0, 1, (T, 1))], -1)
  world, rot = rng.normal(0, 0.01, (T, 3)), rng.normal(0, 0.05, (T, 3))
  world[0] = rot[0] = 0  # Bridge V2: the first action is all zero
  opened = rng.random(T) < 0.5
  frames = np.zeros((T, H, W, 3), np.uint8)
  jpegs = []
  for t in range(T):
    frames[t, :, :, 0] = 30 * t
    cv2.rectangle(frames[t], (40 * t, 100), (40 * t + 120, 220), (0, 200, 90), -1)
    jpegs.append(cv2.imencode(".jpg", frames[t][..., ::-1])[1].tobytes())
  steps = [{"action": {"open_gripper": bool(opened[t]), "rotation_delta": rot[t].astype(np.float32),
                       "terminate_episode": np.float32(t == T - 1), "world_vector": world[t].astype(np.float32)},
            "is_first": t == 0, "is_last": t == T - 1, "is_terminal": t == T - 1,
            "observation": {"image": jpegs[t], "natural_language_embedding": rng.normal(size=512).astype(np.float32),
                            "natural_language_instruction": "put the spoon in the pot", "state": state[t].astype(np.float32)},
            "reward": np.float32(t == T - 1)} for t in range(T)]
  ref = {"state": state.astype(np.float32), "world": world.astype(np.float32), "rot": rot.astype(np.float32),
         "open": opened, "jpegs": jpegs}
  return {"steps": steps}, ref


@pytest.fixture(scope="module")
def bridge(tmp_path_factory):
  tmp = tmp_path_factory.mktemp("bridge")
  rng = np.random.default_rng(0)
  eps = [bridge_episode(rng, T) for T in (4, 3)]
  ar = write_raw(str(tmp / "array_record"), bridge_features(), [e for e, _ in eps])
  to_tfrecord_dataset(ar, str(tmp / "tfrecord"))  # as Open-X publishes it
  ep0 = random_episode(np.random.default_rng(1), 1, H=H, W=W)
  defaults = {"source": "expert", "camera": ep0["camera"], "hand_eye": ep0["hand_eye"]}
  return tmp, [r for _, r in eps], defaults


def test_euler_xyz_matches_scipy():
  rpy = np.random.default_rng(0).uniform(-np.pi, np.pi, (50, 3))
  q = openx.euler_xyz_to_quat(rpy)
  ref = Rotation.from_euler("xyz", rpy).as_matrix()
  np.testing.assert_allclose(Rotation.from_quat(q, scalar_first=True).as_matrix(), ref, atol=1e-12)


@pytest.mark.parametrize("fmt", ["tfrecord", "array_record"])
def test_bridge_layout_through_the_transform(bridge, fmt):
  tmp, refs, defaults = bridge
  eps = list(openx.read_openx(str(tmp / fmt), openx.bridge_transform(), defaults=defaults))
  assert [len(e["image"]) for e in eps] == [3, 2]  # first (all-zero) step dropped
  for ep, ref in zip(eps, refs):
    s = ref["state"][1:].astype(np.float64)
    np.testing.assert_array_equal(ep["pose"][:, :3], s[:, :3].astype(np.float32))
    R = Rotation.from_quat(ep["pose"][:, 3:7], scalar_first=True).as_matrix()
    np.testing.assert_allclose(R, Rotation.from_euler("xyz", s[:, 3:6]).as_matrix(), atol=1e-6)
    np.testing.assert_allclose(ep["action"][:, :3], s[:, :3] + ref["world"][1:], atol=1e-6)
    R_target = Rotation.from_quat(ep["action"][:, 3:7], scalar_first=True).as_matrix()
    np.testing.assert_allclose(R_target, Rotation.from_euler("xyz", s[:, 3:6] + ref["rot"][1:]).as_matrix(), atol=1e-6)
    np.testing.assert_array_equal(ep["action"][:, 7], ref["open"][1:].astype(np.float32))
    np.testing.assert_allclose(ep["gripper"], s[:, 6], atol=1e-7)
    decoded = np.stack([cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)[..., ::-1] for b in ref["jpegs"][1:]])
    assert np.abs(ep["image"].astype(int) - decoded).max() <= 1  # tfds' JPEG decoder vs OpenCV's
    assert ep["task"] == "put the spoon in the pot" and ep["source"] == "expert"
    assert ep["reward"].tolist() == [0.0] * (len(s) - 1) + [1.0]


def test_resize_and_errors(bridge, tmp_path):
  tmp, _, defaults = bridge
  small = {**defaults, "camera": {**defaults["camera"], "height": 60, "width": 80,
                                  "K": [[10.0, 0, 40], [0, 10.0, 30], [0, 0, 1]]}}
  eps = list(openx.read_openx(str(tmp / "tfrecord"), openx.bridge_transform(image_size=(60, 80)), defaults=small))
  assert eps[0]["image"].shape == (3, 60, 80, 3)
  with pytest.raises(ValueError, match=r"transform 'bad' failed \(KeyError: 'wrist_image'\); the steps have keys "
                                       r"\[.*'observation/state'"):
    def bad(steps, md):
      return {"image": steps[0]["observation"]["wrist_image"]}
    next(openx.read_openx(str(tmp / "tfrecord"), bad, defaults=defaults))
  with pytest.raises(ValueError, match=r"field 'camera': missing"):
    next(openx.read_openx(str(tmp / "tfrecord"), openx.bridge_transform(), defaults={"source": "expert"}))
  with pytest.raises(ValueError, match="no split 'val'"):
    next(openx.read_openx(str(tmp / "tfrecord"), openx.bridge_transform(), split="val", defaults=defaults))
  # a shard that lost its last record (same framing, valid checksums) is caught against shardLengths
  import shutil
  from wmdagger_jax.data import tfrecord
  cut = str(tmp_path / "cut")
  shutil.copytree(str(tmp / "tfrecord"), cut)
  shard = os.path.join(cut, next(n for n in os.listdir(cut) if ".tfrecord-" in n))
  records = list(tfrecord.read_tfrecord(shard))
  tfrecord.write_tfrecord(shard, records[:-1])
  with pytest.raises(ValueError, match=r"1 records, dataset_info.json records 2"):
    list(openx.read_openx(cut, openx.bridge_transform(), defaults=defaults))
