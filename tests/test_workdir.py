"""The run directory's safety rules (issue 16): the lock, never deleting what the pipeline did not write,
damaged records named, re-running a complete stage, values refused at start. Fake stages, seconds."""

import json
import os
import pathlib
import socket
import subprocess
import sys
import textwrap
import time

import pytest

from test_pipeline import Calls, load_config, make_specs, run
from wmdagger_jax import config as wm_config
from wmdagger_jax import pipeline
from wmdagger_jax import workdir as wm_workdir

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _dead_pid() -> int:
  p = subprocess.Popen([sys.executable, "-c", "pass"])
  p.wait()
  return p.pid


def _write_lock(wd, **fields):
  wd.mkdir(parents=True, exist_ok=True)
  rec = {"pid": os.getpid(), "host": socket.gethostname(), "started_at": "2026-12-15T10:00:00+00:00",
         "argv": ["train.py", "--workdir", str(wd)], "token": "other", **fields}
  (wd / wm_workdir.LOCK_FILE).write_text(json.dumps(rec))
  return wd / wm_workdir.LOCK_FILE


# ---------------------------------------------------------------------------------------------- the lock


def test_workdir_in_use_is_refused_naming_the_other_run(tmp_path):
  calls = Calls()
  lock = _write_lock(tmp_path, pid=os.getpid())  # a live process on this host: this one
  with pytest.raises(pipeline.WorkdirInUse) as e:
    run(load_config(), tmp_path, calls)
  msg = str(e.value)
  assert f"pid {os.getpid()}" in msg and socket.gethostname() in msg and "2026-12-15T10:00:00" in msg, msg
  assert calls.log == [] and not (tmp_path / "collect").exists() and not (tmp_path / "logs").exists()
  assert json.loads(lock.read_text())["token"] == "other"  # not taken


def test_stale_locks_are_taken_over_with_a_warning(tmp_path):
  calls = Calls()
  cfg = load_config()
  _write_lock(tmp_path / "a", pid=_dead_pid())  # this host, process gone
  out, lines = run(cfg, tmp_path / "a", calls)
  assert out["tokenizer"] == "done" and any("taking over the lock" in l and "is gone" in l for l in lines), lines
  assert not (tmp_path / "a" / wm_workdir.LOCK_FILE).exists()  # released at the end
  lock = _write_lock(tmp_path / "b", host="another-host", pid=1)  # another host, heartbeat 20 min old
  os.utime(lock, (time.time() - 1200, time.time() - 1200))
  out, lines = run(cfg, tmp_path / "b", calls)
  assert out["tokenizer"] == "done" and any("no heartbeat for" in l for l in lines), lines
  _write_lock(tmp_path / "c", host="another-host", pid=1)  # another host, fresh: in use
  with pytest.raises(pipeline.WorkdirInUse, match="another-host"):
    run(cfg, tmp_path / "c", calls)
  lock = _write_lock(tmp_path / "d", pid=os.getpid(), proc_start="1")  # this pid, but started at another time
  assert "another process" in wm_workdir.WorkdirLock(tmp_path / "d").stale_reason(json.loads(lock.read_text()))


def test_lock_heartbeat_refreshes_and_release_keeps_anothers_lock(tmp_path):
  lock = wm_workdir.WorkdirLock(tmp_path, heartbeat_s=0.05)
  lock.acquire()
  os.utime(lock.path, (0, 0))
  time.sleep(0.3)
  assert time.time() - lock.path.stat().st_mtime < 5
  lock.path.write_text(json.dumps({"pid": 1, "host": "x", "token": "someone-else"}))  # taken over meanwhile
  lock.release()
  assert json.loads(lock.path.read_text())["token"] == "someone-else"


HOLDER = textwrap.dedent("""
  import pathlib, sys, time
  sys.path.insert(0, "tests")
  from test_pipeline import load_config
  from wmdagger_jax import pipeline
  wd, go = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
  def collect(ctx):
    (ctx.out_dir / "started").write_text("1")
    for _ in range(600):
      if go.exists():
        break
      time.sleep(0.05)
    return {}
  cfg = load_config()
  cfg.unlock()
  cfg.run.stages = "collect"
  try:
    pipeline.run(cfg, wd, specs={"collect": pipeline.StageSpec("collect", collect, ("seed",), ())}, echo=print)
  except pipeline.WorkdirInUse as e:
    print("REFUSED", e)
    sys.exit(3)
""")


def test_two_processes_on_one_workdir(tmp_path):
  wd, go = tmp_path / "w", tmp_path / "go"
  cmd = [sys.executable, "-c", HOLDER, str(wd), str(go)]
  first = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
  try:
    for _ in range(1200):
      if (wd / "collect.partial" / "started").exists():
        break
      time.sleep(0.05)
    second = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert second.returncode == 3 and f"pid {first.pid}" in second.stdout, second.stdout + second.stderr
  finally:
    go.write_text("1")
    out, _ = first.communicate(timeout=120)
  assert first.returncode == 0, out
  assert (wd / "collect" / pipeline.MARKER).exists() and not (wd / wm_workdir.LOCK_FILE).exists()
  assert len(pipeline.wm_metrics.read_metrics(wd / "logs")) == 2  # one run's start and done events


# ------------------------------------------------------------------------- what the pipeline did not write


@pytest.mark.parametrize("where", ["collect", "collect.partial", "collect.old"])
def test_directories_the_pipeline_did_not_write_are_refused_and_kept(tmp_path, where):
  calls = Calls()
  mine = tmp_path / where / "my_data.txt"
  mine.parent.mkdir(parents=True)
  mine.write_text("notebook 03's outputs")
  cfg = load_config()
  for overwrite in (False, True):
    cfg.unlock()
    cfg.run.overwrite = overwrite
    with pytest.raises(pipeline.StageError, match=rf"{where}.*my_data\.txt.*never deletes"):
      run(cfg, tmp_path, calls)
  assert mine.read_text() == "notebook 03's outputs" and calls.log == []


def test_replacing_a_symlinked_stage_leaves_its_target_alone(tmp_path):
  calls = Calls()
  cfg = load_config()
  run(cfg, tmp_path / "src", calls)
  (tmp_path / "dst").mkdir()
  (tmp_path / "dst" / "collect").symlink_to(tmp_path / "src" / "collect", target_is_directory=True)
  cfg.unlock()
  cfg.data.num_demos, cfg.run.overwrite = 2, True
  out, _ = run(cfg, tmp_path / "dst", calls)
  assert out["collect"] == "done" and not (tmp_path / "dst" / "collect").is_symlink()
  assert (tmp_path / "src" / "collect" / "demos.txt").read_text() == "5"  # the sweep's source intact


def test_a_run_killed_before_the_final_rename_only_renames(tmp_path):
  calls = Calls()
  cfg = load_config()
  run(cfg, tmp_path, calls)
  os.replace(tmp_path / "tokenizer", tmp_path / "tokenizer.partial")  # killed between marker and rename
  calls.log.clear()
  out, lines = run(cfg, tmp_path, calls)
  assert out["tokenizer"] == "done" and calls.log == [] and (tmp_path / "tokenizer" / "tok.txt").exists()
  assert any("completed before an interrupt" in l for l in lines)


# ------------------------------------------------------------------------------------- records and paths


@pytest.mark.parametrize("content", ["{truncated", "[]", '{"config": {}}', '{"fingerprint": 7, "config": {}}'])
def test_damaged_stage_record_names_the_file(tmp_path, content):
  calls = Calls()
  cfg = load_config()
  run(cfg, tmp_path, calls)
  (tmp_path / "collect" / pipeline.MARKER).write_text(content)
  with pytest.raises(pipeline.StageError, match=r"collect/_stage\.json.*damaged.*run\.rerun=collect"):
    run(cfg, tmp_path, calls)
  cfg.unlock()
  cfg.run.rerun = "collect"
  calls.log.clear()
  out, _ = run(cfg, tmp_path, calls)
  assert out["collect"] == "done" and calls.log == ["collect"]


def test_damaged_start_record_names_the_file(tmp_path):
  calls = Calls()
  cfg = load_config()
  with pytest.raises(RuntimeError, match="killed"):
    run(cfg, tmp_path, calls, fail_in="collect")
  (tmp_path / "collect.partial" / pipeline.STARTED).write_text("\x00\x00")
  with pytest.raises(pipeline.StageError, match=r"collect\.partial/_started\.json.*damaged"):
    run(cfg, tmp_path, calls)
  cfg.unlock()
  cfg.run.rerun = "collect"
  out, _ = run(cfg, tmp_path, calls)
  assert out["collect"] == "done"


def test_edited_fingerprint_is_reported_as_an_edit(tmp_path):
  calls = Calls()
  cfg = load_config()
  run(cfg, tmp_path, calls)
  marker = tmp_path / "tokenizer" / pipeline.MARKER
  rec = json.loads(marker.read_text())
  marker.write_text(json.dumps({**rec, "fingerprint": "0123456789abcdef"}))
  with pytest.raises(pipeline.StageError, match=r"fingerprint in .*tokenizer/_stage\.json.*edited or damaged") as e:
    run(cfg, tmp_path, calls)
  assert "upstream stage's outputs changed" not in str(e.value)


def test_workdir_that_is_a_file(tmp_path):
  (tmp_path / "w").write_text("")
  with pytest.raises(pipeline.StageError, match=r"--workdir .*w is a file"):
    run(load_config(), tmp_path / "w", Calls())


def test_read_only_complete_workdir_reruns_to_confirm_all_skipped(tmp_path, monkeypatch):
  calls = Calls()
  cfg = load_config()
  run(cfg, tmp_path, calls)
  before = sorted((p.relative_to(tmp_path), p.stat().st_mtime_ns) for p in tmp_path.rglob("*"))

  def read_only(self):
    raise OSError(30, "Read-only file system", str(self.path))  # EROFS (root ignores chmod)
  monkeypatch.setattr(wm_workdir.WorkdirLock, "acquire", read_only)
  out, _ = run(cfg, tmp_path, calls)
  assert out["collect"] == out["tokenizer"] == "skipped"
  assert sorted((p.relative_to(tmp_path), p.stat().st_mtime_ns) for p in tmp_path.rglob("*")) == before
  cfg.unlock()
  cfg.tokenizer.steps, cfg.run.overwrite = 50, True
  with pytest.raises(pipeline.StageError, match="not writable.*tokenizer"):
    run(cfg, tmp_path, calls)


def test_rerun_rebuilds_a_complete_stage_only(tmp_path):
  calls = Calls()
  cfg = load_config()
  run(cfg, tmp_path, calls)
  (tmp_path / "tokenizer" / "tok.txt").write_text("damaged")
  cfg.unlock()
  cfg.run.overwrite = True
  calls.log.clear()
  run(cfg, tmp_path, calls)
  assert calls.log == []  # overwrite alone skips an unchanged stage
  cfg.run.overwrite, cfg.run.rerun = False, "tokenizer"
  out, _ = run(cfg, tmp_path, calls)
  assert calls.log == ["tokenizer"] and out["collect"] == "skipped"
  assert (tmp_path / "tokenizer" / "tok.txt").read_text() == f"5 steps={cfg.tokenizer.steps}"
  cfg.run.stages, cfg.run.rerun = "collect", "tokenizer"
  with pytest.raises(wm_config.ConfigError, match="run.rerun must name only stages that run.stages selects"):
    run(cfg, tmp_path, calls)


# ----------------------------------------------------------------------------------- refused at start


@pytest.mark.parametrize("path,value,match", [
    ("name", "../../etc", r"name='\.\./\.\./etc' is invalid"),
    ("name", "a/b", r"name='a/b' is invalid"),
    ("name", "..", r"name='\.\.' is invalid"),
    ("tokenizer.ema_decay", 1.0, r"tokenizer\.ema_decay=1\.0 is invalid: expected a number in \[0\.0, 1\.0\)"),
    ("world_model.ema_decay", 1.0, r"world_model\.ema_decay=1\.0 is invalid"),
    ("policy.ema_decay", 1.0, r"policy\.ema_decay=1\.0 is invalid"),
    ("filter.value", float("nan"), r"filter\.value=nan is invalid: expected a finite number"),
    ("filter.value", float("inf"), r"filter\.value=inf is invalid"),
    ("world_model.logit_mean", float("nan"), r"world_model\.logit_mean=nan is invalid"),
    ("filter.min_kept_fraction", 1.5, r"filter\.min_kept_fraction=1\.5 is invalid"),
    ("run.rerun", "tokenizr", r"run\.rerun='tokenizr' is invalid"),
])
def test_values_that_would_break_the_run_are_refused(path, value, match):
  cfg = load_config()
  cfg.unlock()
  sec, _, key = path.rpartition(".")
  (cfg[sec] if sec else cfg)[key] = value
  with pytest.raises(wm_config.ConfigError, match=match):
    wm_config.validate_config(cfg)


def test_every_float_key_refuses_nan_and_inf():
  base = load_config()
  floats = [k for k, v in wm_config.flatten(base).items() if isinstance(v, float)]
  assert "filter.value" in floats and "world_model.logit_mean" in floats
  for key in floats:
    for bad in (float("nan"), float("inf")):
      cfg = load_config()
      cfg.unlock()
      sec, _, name = key.rpartition(".")
      (cfg[sec] if sec else cfg)[name] = bad
      with pytest.raises(wm_config.ConfigError, match=key.replace(".", r"\.")):
        wm_config.validate_config(cfg)


def test_a_torn_metrics_line_of_a_killed_run_is_ended_and_skipped(tmp_path, caplog):
  from wmdagger_jax import metrics
  log = metrics.MetricLogger(tmp_path, tensorboard=False)
  log.write("tokenizer", 10, {"loss": 1.0})
  log.close()
  with open(tmp_path / "metrics.jsonl", "a") as f:
    f.write('{"stage": "tokenizer", "step": 20, "lo')  # killed mid-line
  log = metrics.MetricLogger(tmp_path, tensorboard=False)  # the resumed run
  log.write("tokenizer", 30, {"loss": 0.5})
  log.close()
  assert [r["step"] for r in metrics.read_metrics(tmp_path)] == [10, 30]
  assert any("torn line" in r.getMessage() for r in caplog.records)
