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
