"""TFRecord TFDS datasets (Open X-Embodiment's format) <-> our episodes, without TensorFlow.

Export (`export_rlds`): episodes (or one of our datasets) become an RLDS dataset of TFRecord shards
in TFDS's `<data_dir>/<name>/<version>/` layout, which TF-based loaders (Octo, OpenVLA:
`tfds.builder(name, data_dir=data_dir).as_dataset(split)`) read: `dataset_info.json` (fileFormat
tfrecord, shard lengths) and `features.json` are written through tfds' DatasetInfo, the records are
the tf.train.Example bytes of tfds' own serializer, framed here. Without TensorFlow tfds still
reads the metadata (`tfds.builder`, `builder_from_directory`) and decodes each record with
`info.features.deserialize_example_np`; `read_tfrecord` below frames them.

Import (`convert_tfrecord_dataset`):
OXE datasets are TFDS folders of TFRecord shards, which `as_data_source` cannot open. Their
records are serialized tf.train.Example protos, the same bytes an array_record shard holds, so a
dataset converts by copying every record out of its TFRecord framing
(u64 length | u32 masked crc32c(length) | data | u32 masked crc32c(data), little-endian) into an
`ArrayRecordWriter(path, "group_size:1")` shard of the same name and setting
`fileFormat: array_record` in dataset_info.json (docs/data_formats.md). The copy is written into
a hidden temporary folder with rlds' completion marker and renamed into place, so
`rlds.read_episodes(dst, key_map=...)` reads it, verified, like any of our rounds.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import shutil
import struct
import uuid
from typing import Iterable, Iterator

from wmdagger_jax.data import rlds
from wmdagger_jax.data.episodes import Episode, validate_episode

_MASK_DELTA = 0xA282EAD8


def masked_crc32c(data: bytes) -> int:
  """TFRecord's checksum: crc32c rotated right by 15 bits plus a constant (mod 2^32)."""
  import google_crc32c
  crc = google_crc32c.value(data)
  return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def read_tfrecord(path: str, *, verify_crc: bool = True) -> Iterator[bytes]:
  """The records of one TFRecord file; ValueError naming the file and offset when it is truncated,
  a checksum fails or a record's length exceeds the bytes left in the file (checked before reading,
  so a damaged length with a valid checksum never allocates it)."""
  with open(path, "rb") as f:
    size = os.fstat(f.fileno()).st_size
    offset = 0
    while True:
      header = f.read(12)
      if not header:
        return
      if len(header) < 12:
        raise ValueError(f"{path}: truncated record header at byte {offset}")
      (length,), (crc_len,) = struct.unpack("<Q", header[:8]), struct.unpack("<I", header[8:])
      if verify_crc and masked_crc32c(header[:8]) != crc_len:
        raise ValueError(f"{path}: corrupt record length at byte {offset} (checksum mismatch)")
      left = size - offset - 12
      if length + 4 > left:
        raise ValueError(f"{path}: truncated record at byte {offset}: its length field says {length} bytes, "
                         f"{max(left - 4, 0)} are left in the file (a truncated file or a damaged length)")
      data, footer = f.read(length), f.read(4)
      if len(data) < length or len(footer) < 4:
        raise ValueError(f"{path}: truncated record at byte {offset} ({len(data)} of {length} bytes)")
      if verify_crc and masked_crc32c(data) != struct.unpack("<I", footer)[0]:
        raise ValueError(f"{path}: corrupt record data at byte {offset} (checksum mismatch)")
      offset += 16 + length
      yield data


def write_tfrecord(path: str, records) -> None:
  """Writes records with TFRecord framing (for tests and for handing data to TF users)."""
  with open(path, "wb") as f:
    for r in records:
      _write_record(f, r)


def convert_tfrecord_dataset(src: str, dst: str, *, verify_crc: bool = True) -> str:
  """Copies the TFDS TFRecord dataset folder `src` to an array_record folder `dst` (must not
  exist); `src` is only read. Returns dst."""
  from array_record.python.array_record_module import ArrayRecordWriter
  info_path = os.path.join(src, "dataset_info.json")
  if not os.path.exists(info_path):
    raise FileNotFoundError(f"{src} is not a TFDS dataset folder (no dataset_info.json)")
  with open(info_path) as f:
    info = json.load(f)
  fmt = info.get("fileFormat", "tfrecord")
  if fmt != "tfrecord":
    raise ValueError(f"{info_path}: fileFormat is {fmt!r}, expected 'tfrecord'")
  if os.path.exists(dst):
    raise FileExistsError(f"{dst} exists")
  parent = os.path.dirname(os.path.abspath(dst))
  os.makedirs(parent, exist_ok=True)
  tmp = os.path.join(parent, f".tmp-{os.path.basename(dst)}-{uuid.uuid4().hex[:8]}")
  os.makedirs(tmp)
  try:
    shards, counts = 0, {}
    for name in sorted(os.listdir(src)):
      p = os.path.join(src, name)
      if ".tfrecord-" in name:
        w = ArrayRecordWriter(os.path.join(tmp, name.replace(".tfrecord-", ".array_record-")), "group_size:1")
        split = name.split(".tfrecord-")[0].rsplit("-", 1)[-1]  # <dataset>-<split>.tfrecord-<shard>
        for r in read_tfrecord(p, verify_crc=verify_crc):
          w.write(r)
          counts[split] = counts.get(split, 0) + 1
        w.close()
        shards += 1
      elif name not in ("dataset_info.json", rlds.MARKER) and os.path.isfile(p):  # a new marker is sealed below
        shutil.copyfile(p, os.path.join(tmp, name))
    if shards == 0:
      raise ValueError(f"{src}: no '*.tfrecord-*' shard files")
    for sp in info.get("splits", []):  # the source's own count must match the records it holds
      listed = sum(int(x) for x in sp.get("shardLengths", []))
      if sp.get("name") in counts and listed != counts[sp["name"]]:
        raise ValueError(f"{info_path}: split {sp['name']!r} lists {listed} records in shardLengths, its "
                         f"shards hold {counts[sp['name']]}")
    info["fileFormat"] = "array_record"
    with open(os.path.join(tmp, "dataset_info.json"), "w") as f:
      json.dump(info, f, indent=2)
    rlds.seal_round(tmp, round_index=0, split=None, num_episodes=None, split_episodes=counts)
    os.rename(tmp, dst)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return dst


def export_rlds(episodes: Iterable[Episode] | str, data_dir: str, *, name: str = rlds.DATASET_NAME,
                version: str = "1.0.0", split: str = "train", max_episodes_per_shard: int = 16) -> str:
  """Writes episodes (an iterable, consumed one at a time, or the path of one of our datasets) as
  the RLDS TFRecord dataset `data_dir/name/version/` (module docstring; the RLDS keys of
  data/rlds.py); returns that folder.

  name: a TFDS dataset name (snake_case); version: "X.Y.Z". Every episode is validated first
  (ValueError naming it). Written into a hidden temporary folder and renamed into place, so a
  killed export leaves no half dataset for `tfds.builder` to find. FileExistsError if the version
  folder exists."""
  import tensorflow_datasets as tfds
  if not re.fullmatch(r"[a-z][a-z0-9_]*", name):
    raise ValueError(f"name must be a TFDS dataset name (lower snake_case), got {name!r}")
  if not re.fullmatch(r"\d+\.\d+\.\d+", version):
    raise ValueError(f"version must be 'X.Y.Z', got {version!r}")
  if max_episodes_per_shard < 1:
    raise ValueError(f"max_episodes_per_shard must be >= 1, got {max_episodes_per_shard}")
  if isinstance(episodes, (str, os.PathLike)):
    episodes = rlds.iter_episodes(str(episodes))
  final = os.path.join(data_dir, name, version)
  if os.path.exists(final):
    raise FileExistsError(f"{final} exists: pick another version or data_dir")
  it = iter(episodes)
  first = next(it, None)
  if first is None:
    raise ValueError("export_rlds needs at least one episode")
  first = validate_episode(rlds._as_numpy(first), name="0")
  features = rlds._features(first)
  os.makedirs(os.path.join(data_dir, name), exist_ok=True)
  tmp = os.path.join(data_dir, name, f".tmp-{version}-{uuid.uuid4().hex[:8]}")
  os.makedirs(tmp)
  try:
    lengths, sizes, f = [], [], None
    for i, ep in enumerate(itertools.chain([first], it)):
      if i:
        ep = validate_episode(rlds._as_numpy(ep), name=f"{i}")
        rlds._check_like_first(i, ep, first)
      if i % max_episodes_per_shard == 0:
        if f is not None:
          f.close()
        f = open(os.path.join(tmp, f"shard-{len(lengths)}"), "wb")
        lengths.append(0)
      record = features.serialize_example(rlds._to_example(ep))
      _write_record(f, record)
      lengths[-1] += 1
    f.close()
    template = tfds.core.ShardedFileTemplate(data_dir=tmp, dataset_name=name, split=split, filetype_suffix="tfrecord")
    for k in range(len(lengths)):
      dst = template.sharded_filepath(shard_index=k, num_shards=len(lengths))
      os.rename(os.path.join(tmp, f"shard-{k}"), dst)
      sizes.append(os.path.getsize(dst))
    info = tfds.core.DatasetInfo(
        builder=tfds.core.DatasetIdentity(name=name, version=version, data_dir=tmp, module_name=""),
        description="WM-DAgger RLDS episodes (eye-in-hand image, end-effector pose, gripper, action).",
        features=features)
    info.set_file_format("tfrecord")
    info.set_splits(tfds.core.SplitDict([tfds.core.SplitInfo(
        name=split, shard_lengths=lengths, num_bytes=sum(sizes), filename_template=template)]))
    info.write_to_directory(tmp)
    rlds.seal_round(tmp, round_index=0, split=split, num_episodes=sum(lengths))
    os.rename(tmp, final)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return final


def _write_record(f, r: bytes) -> None:
  n = struct.pack("<Q", len(r))
  f.write(n + struct.pack("<I", masked_crc32c(n)) + r + struct.pack("<I", masked_crc32c(r)))
