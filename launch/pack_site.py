"""The wheels of launch/offline_wheels.sh as one xz-compressed site folder: about 31 MB where the wheels
are 53 MB (their zip deflate compresses the shared libraries less), for copying to a GPU machine through
a size-limited channel.

  python3 launch/pack_site.py WHEEL_DIR ARCHIVE.tar.xz
  # there: mkdir -p /tmp/site && tar -xJf ARCHIVE.tar.xz -C /tmp/site && export PYTHONPATH=/tmp/site:$PWD

Unpacking a wheel into one folder is what `pip install --no-deps --target` does for a wheel without a
`<name>.data/` folder, and any Python can do it here (pip refuses another Python's wheels). A wheel with
a `.data/` folder (scripts, headers or data to install elsewhere) is refused, naming it, before
anything is written; none of offline_wheels.sh's list has one. The archive is written through a
temporary name, so an existing ARCHIVE is replaced only by a whole one.
"""

from __future__ import annotations

import pathlib
import sys
import tarfile
import tempfile
import zipfile


def pack(wheel_dir: str | pathlib.Path, archive: str | pathlib.Path) -> list[str]:
  """Writes `archive` (tar.xz of every wheel in wheel_dir unpacked into one folder); returns the wheels'
  names. ValueError for a missing or empty folder, a file that is not a wheel, or a wheel with .data/."""
  wheel_dir, archive = pathlib.Path(wheel_dir), pathlib.Path(archive)
  if not wheel_dir.is_dir():
    raise ValueError(f"{wheel_dir} is not a folder of wheels (make one with launch/offline_wheels.sh)")
  wheels = sorted(wheel_dir.glob("*.whl"))
  if not wheels:
    raise ValueError(f"{wheel_dir} holds no *.whl files (make them with launch/offline_wheels.sh)")
  for w in wheels:
    if not zipfile.is_zipfile(w):
      raise ValueError(f"{w} is not a wheel (not a zip archive): download it again")
    with zipfile.ZipFile(w) as z:
      data = sorted({n.split("/")[0] for n in z.namelist() if n.split("/")[0].endswith(".data")})
    if data:
      raise ValueError(f"{w} has {data[0]}/ (files pip installs outside the site folder): install it with "
                       f"`pip install --no-deps --target` on a machine of its Python instead")
  with tempfile.TemporaryDirectory() as tmp:
    site = pathlib.Path(tmp) / "site"
    for w in wheels:
      with zipfile.ZipFile(w) as z:
        z.extractall(site)
    archive.parent.mkdir(parents=True, exist_ok=True)  # e.g. build/, absent in a fresh clone
    part = archive.with_name(archive.name + ".part")
    with tarfile.open(part, "w:xz") as tar:
      for p in sorted(site.iterdir()):
        tar.add(p, arcname=p.name)
    part.replace(archive)
  return [w.name for w in wheels]


def main(argv: list[str]) -> int:
  if len(argv) != 2:
    print(__doc__.split("\n\n")[1], file=sys.stderr)
    return 2
  try:
    names = pack(*argv)
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  size = pathlib.Path(argv[1]).stat().st_size
  print(f"{argv[1]}: {len(names)} wheels, {size / 2**20:.1f} MiB")
  return 0


if __name__ == "__main__":
  sys.exit(main(sys.argv[1:]))
