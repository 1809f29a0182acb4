"""The run directory's safety rules: one run at a time (the lock), readable records, and never
deleting what the pipeline did not write. `pipeline.run` applies them; this module holds the parts.

Lock (`WorkdirLock`, the file DIR/_lock.json): created with `open(O_CREAT | O_EXCL)`, which is atomic
on local filesystems and on NFSv3+ (the server checks existence and creates in one operation), so of
two runs started together exactly one gets it. It holds the owner's pid, host, start time and command,
so a refused run can name the run in its way. `fcntl`/`flock` locks were not chosen: on NFS they
depend on a lock daemon that clusters often run without (Lustre mounted `noflock` answers ENOSYS, old
NFS clients make `flock` local to one host), and they cannot say who holds them. The price of a lock
file is that a killed run leaves it behind, so liveness is checked instead of trusted:
  - same host: the lock is stale when its pid no longer runs, or runs a process started at another
    time than the one recorded (a reused pid; /proc where available);
  - another host (its pids cannot be seen): the owner refreshes the file's mtime every
    HEARTBEAT_S seconds; the lock is stale when the mtime is older than STALE_AFTER_S;
  - an empty or unparsable lock file (its writer died within the create-then-write window) is stale
    once it is STALE_EMPTY_S old.
A stale lock is taken over with a warning naming its owner: renamed away (one of several racing
runs wins the rename), checked to be the lock judged stale (else put back), then created anew.

Records: `read_record` turns a damaged `_stage.json` / `_started.json` into a StageError naming the
file and the way out. Removal: `remove_tree` deletes a directory the pipeline wrote with its record
file last (a crash mid-removal leaves a directory that is still recognisably the pipeline's) and
unlinks, never follows, a symlinked stage (sweeps link stages of other run directories).
`link_outputs` takes a method's outputs from a stage's last complete run by hard links.

Writes: `write_atomic` is the one way the package writes a file or directory of a run in place
(built under a temporary name beside it, then renamed over it: a reader sees the old version or
the new one, never half of one); `write_json`, `write_text` and `write_npz` are its common cases.
(The RLDS writers of `data/` keep their own protocol: hidden `.tmp-*` rounds, fsync, a marker.)
"""

from __future__ import annotations

import datetime
import json
import logging
import os
import pathlib
import shutil
import socket
import sys
import threading
import time
import uuid
from typing import Any, Callable, Iterable

import numpy as np

LOCK_FILE = "_lock.json"
HEARTBEAT_S = 30.0
STALE_AFTER_S = 600.0
STALE_EMPTY_S = 60.0
log = logging.getLogger(__name__)


class StageError(RuntimeError):
  """A stage cannot run as asked (config changed, dependency missing, workdir in use, holding what the
  pipeline did not write, or a damaged record); the message says why and what to do."""


class WorkdirInUse(StageError):
  """Another live run holds the workdir's lock; the message names it (pid, host, start time)."""


def _proc_start(pid: int) -> str | None:
  """The start time of process `pid` in clock ticks since boot (Linux /proc), or None elsewhere."""
  try:
    stat = pathlib.Path(f"/proc/{pid}/stat").read_text()
    return stat[stat.rindex(")") + 2:].split()[19]  # field 22 of proc(5), after "pid (comm) "
  except (OSError, ValueError, IndexError):
    return None


def _pid_alive(pid: int) -> bool:
  try:
    os.kill(pid, 0)
  except ProcessLookupError:
    return False
  except PermissionError:  # exists, another user's
    return True
  return True


def describe(holder: dict) -> str:
  cmd = " ".join(holder.get("argv", []))[:200]
  return (f"pid {holder.get('pid')} on host {holder.get('host')!r}, started {holder.get('started_at')}"
          + (f" ({cmd})" if cmd else ""))


class WorkdirLock:
  """The exclusive lock of one run directory (module docstring: O_EXCL lock file + liveness check).

      lock = WorkdirLock(workdir); lock.acquire()   # WorkdirInUse if another live run holds it
      ...; lock.release()                            # or use it as a context manager

  `acquire` raises OSError (e.g. EROFS, EACCES) when the directory is not writable; the caller
  decides whether a read-only directory is acceptable. heartbeat_s / stale_after_s are seconds.
  """

  def __init__(self, workdir, *, heartbeat_s: float = HEARTBEAT_S, stale_after_s: float = STALE_AFTER_S,
               warn=None):
    self.path = pathlib.Path(workdir) / LOCK_FILE
    self.heartbeat_s, self.stale_after_s = heartbeat_s, stale_after_s
    self.warn = warn or log.warning
    self.token = uuid.uuid4().hex
    self._stop = threading.Event()
    self._thread = None
    self.held = False

  def _record(self) -> dict:
    pid = os.getpid()
    return {"pid": pid, "host": socket.gethostname(), "proc_start": _proc_start(pid), "token": self.token,
            "started_at": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            "argv": [os.path.basename(sys.argv[0])] + sys.argv[1:] if sys.argv else []}

  def _read(self) -> dict | None:
    try:
      holder = json.loads(self.path.read_text())
      return holder if isinstance(holder, dict) else None
    except (OSError, ValueError):
      return None

  def stale_reason(self, holder: dict | None) -> str | None:
    """Why the lock held by `holder` (the parsed lock file, None if unreadable) is stale, or None
    when its owner may still be running."""
    try:
      age = time.time() - self.path.stat().st_mtime
    except FileNotFoundError:
      return "it was removed"
    if holder is None:
      return f"the lock file is unreadable and {age:.0f} s old" if age > STALE_EMPTY_S else None
    if holder.get("host") == socket.gethostname() and isinstance(holder.get("pid"), int):
      pid = holder["pid"]
      if not _pid_alive(pid):
        return f"process {pid} is gone"
      now = _proc_start(pid)
      if holder.get("proc_start") and now and now != holder["proc_start"]:
        return f"pid {pid} now belongs to another process"
      return None
    if age > self.stale_after_s:
      return f"no heartbeat for {age:.0f} s (the owner refreshes it every {self.heartbeat_s:.0f} s)"
    return None

  def acquire(self) -> None:
    record = json.dumps(self._record(), indent=1)
    for _ in range(5):
      try:
        fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
      except FileExistsError:
        holder = self._read()
        why = self.stale_reason(holder)
        if why is None:
          raise WorkdirInUse(
              f"{self.path.parent} is in use by another run: {describe(holder or {})}. Wait for it to "
              f"finish, or stop it; if that run is gone and this message persists, remove {self.path}.")
        self.warn(f"{self.path.parent}: taking over the lock of {describe(holder or {})}: {why}")
        self._break(holder)
        continue
      try:
        os.write(fd, record.encode())
        os.fsync(fd)
      finally:
        os.close(fd)
      self.held = True
      self._thread = threading.Thread(target=self._heartbeat, name="workdir-lock-heartbeat", daemon=True)
      self._thread.start()
      return
    raise WorkdirInUse(f"{self.path}: could not take the lock (other runs are taking it over at the same time)")

  def _break(self, holder: dict | None) -> None:
    """Moves the stale lock away; puts it back if what was moved is not the lock judged stale."""
    aside = self.path.with_name(f".{LOCK_FILE}.stale.{self.token}")
    try:
      os.rename(self.path, aside)
    except FileNotFoundError:  # another run broke it first
      return
    if self._read_path(aside) != holder:  # a fresh lock was created in between: restore it
      try:
        os.link(aside, self.path)
      except FileExistsError:
        pass
    aside.unlink(missing_ok=True)

  @staticmethod
  def _read_path(p: pathlib.Path):
    try:
      d = json.loads(p.read_text())
      return d if isinstance(d, dict) else None
    except (OSError, ValueError):
      return None

  def _heartbeat(self) -> None:
    warned = False
    while not self._stop.wait(self.heartbeat_s):
      holder = self._read()
      if holder is not None and holder.get("token") != self.token and not warned:
        self.warn(f"{self.path.parent}: the lock was taken over by {describe(holder)} while this run "
                  f"holds it; two runs are now writing this directory")
        warned = True
      try:
        os.utime(self.path)
      except OSError:
        pass

  def release(self) -> None:
    if not self.held:
      return
    self._stop.set()
    if self._thread is not None:
      self._thread.join(timeout=5)
    holder = self._read()
    if holder is not None and holder.get("token") == self.token:
      self.path.unlink(missing_ok=True)
    self.held = False

  def __enter__(self):
    self.acquire()
    return self

  def __exit__(self, *exc):
    self.release()


def read_record(path: pathlib.Path, *, what: str, fix: str, types: dict | None = None) -> dict | None:
  """The JSON record at `path` (None if absent); StageError naming the file, what it records and
  `fix` when it is not a JSON object whose fields `types` ({name: type}) have those types."""
  path = pathlib.Path(path)
  try:
    text = path.read_text(encoding="utf-8")
  except FileNotFoundError:
    return None
  except OSError as e:
    raise StageError(f"{path} ({what}) cannot be read: {e}. {fix}") from None
  try:
    rec = json.loads(text)
  except ValueError as e:
    raise StageError(f"{path} ({what}) is damaged: not JSON ({e}). {fix}") from None
  if not isinstance(rec, dict):
    raise StageError(f"{path} ({what}) is damaged: expected a JSON object, got {type(rec).__name__}. {fix}")
  for k, typ in (types or {}).items():
    if not isinstance(rec.get(k), typ):
      raise StageError(f"{path} ({what}) is damaged: field {k!r} is {type(rec.get(k)).__name__ if k in rec else 'missing'}, "
                       f"expected {typ.__name__}. {fix}")
  return rec


def refuse_foreign(d: pathlib.Path, record: str, what: str) -> None:
  """StageError if `d` exists and is not an empty directory or one holding `record` (the file the
  pipeline writes first into every directory it makes): the pipeline did not write it."""
  d = pathlib.Path(d)
  if d.is_symlink() and not d.exists():
    raise StageError(f"{d} is a broken symbolic link: remove it, then re-run")
  if d.exists() and not d.is_dir():
    raise StageError(f"{d} is a file where the pipeline keeps a directory: move it elsewhere, then re-run")
  if d.is_dir() and not (d / record).exists() and any(d.iterdir()):
    raise StageError(
        f"{d} {what} (it has no {record}) and holds: {listing(d)}. The pipeline never deletes what it did "
        f"not write: move it elsewhere (e.g. mv {d} {d}.mine), then re-run.")


def listing(d: pathlib.Path, limit: int = 6) -> str:
  """A short listing of directory d's entries, for messages."""
  try:
    names = sorted(p.name + ("/" if p.is_dir() else "") for p in pathlib.Path(d).iterdir())
  except OSError as e:
    return f"(unreadable: {e})"
  if not names:
    return "(empty)"
  return ", ".join(names[:limit]) + (f", ... ({len(names)} entries)" if len(names) > limit else "")


def remove_tree(d: pathlib.Path, keep_last: str) -> None:
  """Removes the directory `d` that the pipeline wrote, deleting `d/keep_last` (its record) last; a
  symlink is unlinked, never followed."""
  d = pathlib.Path(d)
  if d.is_symlink():
    d.unlink()
    return
  if not d.exists():
    return
  for child in d.iterdir():
    if child.name == keep_last:
      continue
    if child.is_dir() and not child.is_symlink():
      shutil.rmtree(child)
    else:
      child.unlink()
  (d / keep_last).unlink(missing_ok=True)
  d.rmdir()


def link_outputs(src_root: pathlib.Path, dst_root: pathlib.Path, relpaths: Iterable[str]) -> None:
  """Each of `relpaths` (a file or a directory) of src_root appears under dst_root as hard links
  (copies where the filesystem refuses), whole or not at all (built beside it, then renamed); a path
  missing in src_root, or already in dst_root, is skipped. The per-method stages use it to take a
  method's outputs from their last complete run (workdir/<stage>/, replaced only once this run
  completes) into out_dir; outputs are only ever replaced by rename, never edited, so a link is safe."""
  for rel in relpaths:
    src, dst = pathlib.Path(src_root) / rel, pathlib.Path(dst_root) / rel
    if dst.exists() or not src.exists():
      continue
    write_atomic(dst, lambda tmp: (shutil.copytree(src, tmp, copy_function=_link_or_copy, symlinks=True)
                                   if src.is_dir() else _link_or_copy(src, tmp)))


def _link_or_copy(src, dst) -> None:
  try:
    os.link(src, dst)
  except OSError:
    shutil.copy2(src, dst)


# ----------------------------------------------------------------------------------------------------
# Atomic writes


def write_atomic(path, build: Callable[[pathlib.Path], Any]) -> pathlib.Path:
  """`build(tmp)` makes a file or directory at `tmp` (a hidden name beside `path`, removed first if a
  killed writer left it), which is then renamed over `path` (os.replace: atomic on POSIX); returns
  `path`. Parent directories are created."""
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
  if tmp.is_dir() and not tmp.is_symlink():
    shutil.rmtree(tmp)
  elif tmp.exists() or tmp.is_symlink():
    tmp.unlink()
  build(tmp)
  os.replace(tmp, path)
  return path


def json_default(o):
  """json.dumps' `default` of the package: arrays as lists, paths as strings."""
  if hasattr(o, "tolist"):
    return o.tolist()
  if isinstance(o, pathlib.Path):
    return str(o)
  raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def to_json(obj, *, indent: int = 2) -> str:
  """JSON text with sorted keys; numpy/JAX arrays as lists, paths as strings."""
  return json.dumps(obj, indent=indent, sort_keys=True, default=json_default)


def write_json(path, obj, *, indent: int = 2) -> pathlib.Path:
  """`to_json(obj)` written atomically (UTF-8)."""
  return write_text(path, to_json(obj, indent=indent))


def write_text(path, text: str) -> pathlib.Path:
  """`text` written atomically (UTF-8)."""
  return write_atomic(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def write_npz(path, **arrays) -> pathlib.Path:
  """An uncompressed npz of `arrays` written atomically: a file on disk is always complete."""
  def build(tmp):
    with open(tmp, "wb") as f:
      np.savez(f, **arrays)
  return write_atomic(path, build)
