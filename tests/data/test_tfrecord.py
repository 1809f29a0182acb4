"""TFRecord (Open X-Embodiment) datasets converted to array_record without TensorFlow."""

import json
import os

import numpy as np
import pytest

from wmdagger_jax.data import rlds, tfrecord

pytest.importorskip("tensorflow_datasets")
pytest.importorskip("google_crc32c")
from test_rlds import oxe_example, oxe_features, tree_hashes, write_raw  # noqa: E402

KEY_MAP = {"wrist_image": "image", "state": "pose", "language_instruction": "task"}


def test_crc32c_check_value():
  import google_crc32c
  assert google_crc32c.value(b"123456789") == 0xE3069283  # the CRC-32C catalogue check value


def to_tfrecord_dataset(src, dst):
  """An OXE-style TFRecord folder holding the same serialized examples as the array_record `src`."""
  from array_record.python.array_record_module import ArrayRecordReader
  os.makedirs(dst)
  for name in os.listdir(src):
    if ".array_record-" in name:
      r = ArrayRecordReader(os.path.join(src, name))
      records = r.read_all()
      r.close()
      tfrecord.write_tfrecord(os.path.join(dst, name.replace(".array_record-", ".tfrecord-")), records)
    elif name == "dataset_info.json":
      info = json.load(open(os.path.join(src, name)))
      del info["fileFormat"]  # older TFDS folders: tfrecord by default
      json.dump(info, open(os.path.join(dst, name), "w"))
    else:
      open(os.path.join(dst, name), "wb").write(open(os.path.join(src, name), "rb").read())


@pytest.fixture
def oxe_tfrecord(tmp_path, make_episode):
  eps = [make_episode(np.random.default_rng(i), 3 + i, sim_state=False) for i in range(4)]
  a = write_raw(str(tmp_path / "ar"), oxe_features(), [oxe_example(ep) for ep in eps])
  to_tfrecord_dataset(a, str(tmp_path / "tfr"))
  defaults = {"source": "expert", "camera": eps[0]["camera"], "hand_eye": eps[0]["hand_eye"]}
  return str(tmp_path / "tfr"), eps, defaults


def test_convert_and_read(tmp_path, oxe_tfrecord):
  src, eps, defaults = oxe_tfrecord
  with pytest.raises(ValueError, match="convert_tfrecord_dataset"):
    rlds.read_episodes(src, key_map=KEY_MAP, defaults=defaults)
  before = tree_hashes(src)
  dst = tfrecord.convert_tfrecord_dataset(src, str(tmp_path / "converted"))
  assert tree_hashes(src) == before
  back = rlds.read_episodes(dst, key_map=KEY_MAP, defaults=defaults)
  assert len(back) == 4
  for a, b in zip(eps, back):
    for k in ("image", "pose", "gripper", "action"):
      np.testing.assert_array_equal(a[k], b[k])
  assert not [n for n in os.listdir(tmp_path) if n.startswith(".tmp-")]
  with pytest.raises(FileExistsError):
    tfrecord.convert_tfrecord_dataset(src, dst)


@pytest.mark.parametrize("damage", ["truncate", "flip"])
def test_damaged_tfrecord_shard(tmp_path, oxe_tfrecord, damage):
  src, _, _ = oxe_tfrecord
  shard = os.path.join(src, [n for n in os.listdir(src) if ".tfrecord-" in n][0])
  data = bytearray(open(shard, "rb").read())
  if damage == "truncate":
    data = data[:-7]
  else:
    data[30] ^= 0x01
  open(shard, "wb").write(bytes(data))
  before = tree_hashes(str(tmp_path))
  with pytest.raises(ValueError, match="truncated record" if damage == "truncate" else "checksum mismatch"):
    tfrecord.convert_tfrecord_dataset(src, str(tmp_path / "converted"))
  assert tree_hashes(str(tmp_path)) == before  # nothing left behind, source untouched


@pytest.fixture
def exported(tmp_path, make_episode):
  rng = np.random.default_rng(3)
  eps = [make_episode(rng, 2 + i, meta={"success": i % 2 == 0, "seed": i}) for i in range(5)]
  eps[1]["reward"] = rng.normal(size=3).astype(np.float32)
  d = tfrecord.export_rlds(iter(eps), str(tmp_path / "tfds"), name="wmdagger_push", version="1.2.0",
                           max_episodes_per_shard=2)
  return d, eps


def test_export_is_a_tfds_tfrecord_dataset_read_by_tfds_without_tf(tmp_path, exported):
  import tensorflow_datasets as tfds
  d, eps = exported
  assert d == str(tmp_path / "tfds" / "wmdagger_push" / "1.2.0")
  shards = sorted(n for n in os.listdir(d) if ".tfrecord-" in n)
  assert shards == [f"wmdagger_push-train.tfrecord-0000{k}-of-00003" for k in range(3)]
  builder = tfds.builder("wmdagger_push", data_dir=str(tmp_path / "tfds"))  # Octo / OpenVLA's entry point
  assert builder.info.file_format.value == "tfrecord" and builder.info.version == "1.2.0"
  assert builder.info.splits["train"].num_examples == 5 and builder.info.splits["train"].shard_lengths == [2, 2, 1]
  # tfds' own numpy parser of tf.train.Example (no TensorFlow) on the records framed in the files
  records = [r for p in builder.info.splits["train"].filepaths for r in tfrecord.read_tfrecord(str(p))]
  assert len(records) == 5
  for ep, rec in zip(eps, records):
    ex = builder.info.features.deserialize_example_np(rec)
    steps = [ex["steps"][t] for t in range(len(ex["steps"]))]
    np.testing.assert_array_equal(np.stack([s["observation"]["image"] for s in steps]), ep["image"])
    np.testing.assert_array_equal(np.stack([s["observation"]["pose"] for s in steps]), ep["pose"])
    np.testing.assert_array_equal(np.stack([s["action"] for s in steps]), ep["action"])
    assert [bool(s["is_last"]) for s in steps] == [False] * (len(steps) - 1) + [True]
    assert bool(steps[-1]["is_terminal"]) == ep["meta"]["success"]
    assert ex["episode_metadata"]["task"] == b"push"
    np.testing.assert_array_equal(ex["episode_metadata"]["sim_state"]["qvel"], ep["sim_state"]["qvel"])  # float64 exact
  assert tfds.builder_from_directory(d).info.splits["train"].num_examples == 5
  assert not [n for n in os.listdir(tmp_path / "tfds" / "wmdagger_push") if n.startswith(".tmp-")]


def test_export_round_trips_through_our_reader(tmp_path, exported):
  d, eps = exported
  back = rlds.read_episodes(tfrecord.convert_tfrecord_dataset(d, str(tmp_path / "ar")))
  from wmdagger_jax.data.episodes import episodes_equal
  assert len(back) == 5 and all(episodes_equal(a, b) for a, b in zip(eps, back))
  # an existing dataset of ours exports from its path; bad names and existing versions are refused
  src = rlds.write_episodes(str(tmp_path / "ours"), eps[:2])
  d2 = tfrecord.export_rlds(src, str(tmp_path / "tfds"), name="wmdagger_push", version="2.0.0")
  assert len(os.listdir(d2)) == 4  # info, features, marker, one shard
  with pytest.raises(FileExistsError):
    tfrecord.export_rlds(eps, str(tmp_path / "tfds"), name="wmdagger_push", version="2.0.0")
  with pytest.raises(ValueError, match="TFDS dataset name"):
    tfrecord.export_rlds(eps, str(tmp_path / "tfds"), name="Push-Data")
  bad = dict(eps[1], gripper=np.full(3, 2.0, np.float32))
  with pytest.raises(ValueError, match=r"episode '1': field 'gripper'"):
    tfrecord.export_rlds([eps[0], bad], str(tmp_path / "tfds"), name="broken")
  assert os.listdir(tmp_path / "tfds" / "broken") == []  # nothing half-written for tfds.builder to find


def test_export_reads_with_tf_data(tmp_path, exported):
  """The tf.data path of Octo / OpenVLA loaders; runs only where TensorFlow is installed."""
  tf = pytest.importorskip("tensorflow", reason="TensorFlow is optional; the export is read without it above")
  import tensorflow_datasets as tfds
  d, eps = exported
  ds = tfds.builder("wmdagger_push", data_dir=str(tmp_path / "tfds")).as_dataset(split="train")
  got = list(tfds.as_numpy(ds))  # nested steps datasets become iterables of numpy dicts
  assert len(got) == 5 and isinstance(ds, tf.data.Dataset)
  for ep, ex in zip(eps, got):
    steps = list(ex["steps"])
    np.testing.assert_array_equal(np.stack([s["observation"]["image"] for s in steps]), ep["image"])
    np.testing.assert_array_equal(np.stack([s["action"] for s in steps]), ep["action"])


def test_huge_record_length_with_a_valid_checksum(tmp_path):
  import struct
  path = str(tmp_path / "x.tfrecord-00000-of-00001")
  tfrecord.write_tfrecord(path, [b"first record", b"second"])
  n = struct.pack("<Q", 1 << 60)  # a length no file holds, with its correct checksum
  with open(path, "ab") as f:
    f.write(n + struct.pack("<I", tfrecord.masked_crc32c(n)) + b"tail")
  got = []
  with pytest.raises(ValueError, match=r"truncated record at byte 50: its length field says 1152921504606846976 bytes, 0 are left"):
    for r in tfrecord.read_tfrecord(path):
      got.append(r)
  assert got == [b"first record", b"second"]


def test_converted_dataset_records_its_episode_count(tmp_path, oxe_tfrecord):
  src, _, defaults = oxe_tfrecord
  dst = tfrecord.convert_tfrecord_dataset(src, str(tmp_path / "converted"))
  assert json.load(open(os.path.join(dst, rlds.MARKER)))["split_episodes"] == {"train": 4}
  info = os.path.join(dst, "dataset_info.json")
  text = open(info).read()
  assert text.count('"4"') == 1
  open(info, "w").write(text.replace('"4"', '"3"'))  # same size
  with pytest.raises(ValueError, match="reads as 3 episodes, but its writer recorded 4"):
    rlds.read_episodes(dst, key_map=KEY_MAP, defaults=defaults)
