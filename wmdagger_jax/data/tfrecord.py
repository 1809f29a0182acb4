"""TFRecord TFDS datasets (Open X-Embodiment's format) -> array_record, without TensorFlow.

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

import json
import os
import shutil
import struct
import uuid
from typing import Iterator

_MASK_DELTA = 0xA282EAD8


def masked_crc32c(data: bytes) -> int:
  """TFRecord's checksum: crc32c rotated right by 15 bits plus a constant (mod 2^32)."""
  import google_crc32c
  crc = google_crc32c.value(data)
  return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def read_tfrecord(path: str, *, verify_crc: bool = True) -> Iterator[bytes]:
  """The records of one TFRecord file; ValueError naming the file and offset when it is truncated
  or a checksum fails."""
  with open(path, "rb") as f:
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
      n = struct.pack("<Q", len(r))
      f.write(n + struct.pack("<I", masked_crc32c(n)) + r + struct.pack("<I", masked_crc32c(r)))


def convert_tfrecord_dataset(src: str, dst: str, *, verify_crc: bool = True) -> str:
  """Copies the TFDS TFRecord dataset folder `src` to an array_record folder `dst` (must not
  exist); `src` is only read. Returns dst."""
  from array_record.python.array_record_module import ArrayRecordWriter
  from wmdagger_jax.data import rlds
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
    shards = 0
    for name in sorted(os.listdir(src)):
      p = os.path.join(src, name)
      if ".tfrecord-" in name:
        w = ArrayRecordWriter(os.path.join(tmp, name.replace(".tfrecord-", ".array_record-")), "group_size:1")
        for r in read_tfrecord(p, verify_crc=verify_crc):
          w.write(r)
        w.close()
        shards += 1
      elif name != "dataset_info.json" and os.path.isfile(p):
        shutil.copyfile(p, os.path.join(tmp, name))
    if shards == 0:
      raise ValueError(f"{src}: no '*.tfrecord-*' shard files")
    info["fileFormat"] = "array_record"
    with open(os.path.join(tmp, "dataset_info.json"), "w") as f:
      json.dump(info, f, indent=2)
    rlds.seal_round(tmp, round_index=0, split=None, num_episodes=None)
    os.rename(tmp, dst)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return dst
