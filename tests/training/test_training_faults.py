"""Training under faults (issue 16): SIGTERM/SIGINT checkpoint and resume, damaged checkpoints, a full disk,
the default checkpoint interval, the EMA's bias correction. Tiny linear model, seconds each."""

import json
import logging
import os
import pathlib
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from test_training import _data, _loss, _params
from wmdagger_jax import config as wm_config
from wmdagger_jax.training import checkpoint as ckpt_lib
from wmdagger_jax.training.checkpoint import Checkpointer, CheckpointWriteError
from wmdagger_jax.training.loop import TrainingInterrupted, checkpoint_interval, train_loop
from wmdagger_jax.training.state import create_train_state, ema_decay_at, make_optimizer
from wmdagger_jax.training.steps import make_train_step

ROOT = pathlib.Path(__file__).resolve().parents[2]
OPT, _ = make_optimizer(0.05, 12, 2, weight_decay=0.01)
STEP = make_train_step(_loss, OPT, ema_decay=0.8, ema_bias_correction=True)


def _run(n, d, get_batch=_data, every=3):
  with Checkpointer(d) as ck:
    return train_loop(state=create_train_state(_params(), OPT), train_step=STEP, get_batch=get_batch, num_steps=n,
                      rng=jax.random.key(3), checkpointer=ck, checkpoint_every=every)


def _equal(a, b):
  jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)), a, b)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_stop_signal_finishes_the_step_checkpoints_and_resumes_bit_exactly(tmp_path, sig):
  before = signal.getsignal(sig)
  full = _run(12, tmp_path / "a")

  def batch(step):
    if step == 4:
      os.kill(os.getpid(), sig)  # arrives while step 4 is being prepared
    return _data(step)
  with pytest.raises(TrainingInterrupted, match=rf"{signal.Signals(sig).name} received: training stopped after "
                                                rf"step 5; its checkpoint is in .*b; re-run") as e:
    _run(12, tmp_path / "b", batch)
  assert e.value.step == 5 and e.value.signum == sig and signal.getsignal(sig) is before
  with Checkpointer(tmp_path / "b") as ck:
    assert ck.all_steps() == [3, 5]
  _equal(_run(12, tmp_path / "b"), full)


def test_default_interval_gives_several_checkpoints(tmp_path):
  assert [checkpoint_interval(0, n) for n in (1000, 2500, 3, 1)] == [200, 500, 1, 1]
  assert checkpoint_interval(7, 1000) == 7
  c = wm_config.base_config()
  assert c.tokenizer.checkpoint_every == c.world_model.checkpoint_every == c.policy.checkpoint_every == 0
  saved = []
  real = Checkpointer.save
  ck = Checkpointer(tmp_path / "c", max_to_keep=10)
  ck.save = lambda step, *a, **kw: saved.append(step) or real(ck, step, *a, **kw)
  train_loop(state=create_train_state(_params(), OPT), train_step=STEP, get_batch=_data, num_steps=12,
             rng=jax.random.key(3), checkpointer=ck, checkpoint_every=0)
  ck.close()
  assert saved == [3, 6, 9, 12]


def _damage(step_dir):
  for f in step_dir.rglob("*"):
    if f.is_file() and f.parent.name == "d":  # the ocdbt data files of the state item
      f.write_bytes(f.read_bytes()[:10])


# Restoring a damaged checkpoint fails inside orbax's asyncio restore (tensorstore: "Requested byte
# range ... is not valid"); afterwards a callback reaches an asyncio loop already closed
# (call_soon_threadsafe: "Event loop is closed"), which Python reports as unraisable, outside our code.
# The fallback itself is what is tested.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_damaged_latest_checkpoint_falls_back_and_is_set_aside(tmp_path, caplog):
  full = _run(12, tmp_path / "a")
  _run(6, tmp_path / "b")  # checkpoints 3 and 6
  _damage(tmp_path / "b" / "6")
  with caplog.at_level(logging.WARNING):
    resumed = _run(12, tmp_path / "b")
  _equal(resumed, full)  # resumed from step 3, the same data order: the same weights
  assert any("checkpoint step 6" in r.getMessage() and "falling back" in r.getMessage() for r in caplog.records)
  with Checkpointer(tmp_path / "b") as ck:
    assert (tmp_path / "b.damaged" / "6").is_dir() and ck.all_steps() == [9, 12]
  # every checkpoint damaged: training starts again (and says so)
  _run(6, tmp_path / "c")
  for s in ("3", "6"):
    _damage(tmp_path / "c" / s)
  caplog.clear()
  with caplog.at_level(logging.WARNING):
    _equal(_run(12, tmp_path / "c"), full)
  assert any("training starts again from step 0" in r.getMessage() for r in caplog.records)
  assert sorted(p.name for p in (tmp_path / "c.damaged").iterdir()) == ["3", "6"]


def test_disk_full_is_one_message(tmp_path, monkeypatch, caplog):
  """orbax's disk-full failure as it looks (an absl ERROR with the traceback per save thread, asyncio's
  per unretrieved write task, then this ValueError): CheckpointWriteError, one message, and none of
  those tracebacks logged."""
  msg = ('RESOURCE_EXHAUSTED: Error writing "w/0" in OCDBT database at local file "...": Failed to write 4276224 '
         "bytes to file 4: No space left on device [os_error_code='28']")

  def full_disk(self, *a, **kw):
    try:
      raise ValueError(msg)
    except ValueError as e:
      logging.getLogger("absl").exception("_SignalingThread.run() raised an exception: %s", msg)
      logging.getLogger("asyncio").error("Task exception was never retrieved", exc_info=(ValueError, e, None))
      raise
  monkeypatch.setattr(ocp.CheckpointManager, "save", full_disk)
  with caplog.at_level(logging.WARNING):
    with pytest.raises(CheckpointWriteError, match=r"no space left on device writing the checkpoint of step 3 to "
                                                   r".*d: free space there .* training starts again") as e:
      _run(6, tmp_path / "d")
  assert "\n" not in str(e.value) and e.value.__cause__ is None
  assert not [r for r in caplog.records if "raised an exception" in r.getMessage() or "never retrieved" in r.getMessage()]
  assert ckpt_lib._is_disk_full(e.value)


def test_ema_bias_correction_is_the_normalised_average():
  d = 0.9
  np.testing.assert_allclose([float(ema_decay_at(d, t)) for t in (1, 2, 3)],
                             [0.0, d * (1 - d) / (1 - d ** 2), d * (1 - d ** 2) / (1 - d ** 3)], rtol=1e-6)
  assert float(ema_decay_at(d, 5, bias_correction=False)) == pytest.approx(d)
  assert float(ema_decay_at(0.999, 10 ** 6)) == pytest.approx(0.999, rel=1e-6)
  for corrected in (True, False):
    step = make_train_step(_loss, OPT, ema_decay=d, ema_bias_correction=corrected)
    state = create_train_state({"w": jnp.full((4, 3), 3.0), "b": jnp.zeros((3,))}, OPT)
    history = [np.asarray(state.params["w"])]
    for i in range(6):
      state, _ = step(state, _data(i), jax.random.key(0))
      history.append(np.asarray(state.params["w"]))
    t = len(history) - 1
    if corrected:  # sum_i d^(t-i) p_i / sum_i d^(t-i), i = 1..t: no weight on the initial 3.0s
      w = np.array([d ** (t - i) for i in range(1, t + 1)])
      ref = np.tensordot(w / w.sum(), np.stack(history[1:]), 1)
    else:  # d^t p_0 + sum_i (1 - d) d^(t-i) p_i
      ref = d ** t * history[0] + sum((1 - d) * d ** (t - i) * history[i] for i in range(1, t + 1))
    np.testing.assert_allclose(np.asarray(state.ema_params["w"]), ref, rtol=2e-5, atol=1e-6)


@pytest.mark.slow
def test_cli_sigterm_checkpoints_exits_nonzero_and_resumes(tmp_path):
  """The real tokenizer stage through `python -m wmdagger_jax.train`: SIGTERM mid-training -> exit 143
  with the message, checkpoint of that step; the same command resumes from it and completes."""
  from synthetic_plane import make_episodes
  from wmdagger_jax import pipeline
  from wmdagger_jax.data import rlds
  from test_pipeline import load_config
  wd = tmp_path / "w"
  args = ["--config", str(ROOT / "configs/push.py:tiny"), "--workdir", str(wd), "--config.run.stages=tokenizer",
          "--config.run.progress=False", "--config.run.log_every=2", "--config.sim.image_size=(32, 32)",
          "--config.tokenizer.steps=400", "--config.tokenizer.batch_size=4", "--config.tokenizer.base_channels=8"]
  cfg = load_config()
  cfg.unlock()
  cfg.sim.image_size, cfg.tokenizer.steps, cfg.tokenizer.batch_size, cfg.tokenizer.base_channels = (32, 32), 400, 4, 8
  specs = pipeline.registered_stages()
  rlds.write_episodes(str(wd / "collect" / "demos"), make_episodes(2, 12, size=32, seed=0, source="expert"))
  (wd / "collect" / pipeline.MARKER).write_text(json.dumps({
      "fingerprint": pipeline.fingerprints(cfg, specs)["collect"],
      "config": pipeline._section_values(cfg, specs["collect"])}))
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  proc = subprocess.Popen([sys.executable, "-m", "wmdagger_jax.train", *args], cwd=ROOT, env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
  log = wd / "logs" / "metrics.jsonl"
  for _ in range(6000):
    if log.exists() and '"step": 6' in log.read_text():
      break
    time.sleep(0.05)
  proc.send_signal(signal.SIGTERM)
  out, err = proc.communicate(timeout=600)
  assert proc.returncode == 128 + signal.SIGTERM, out[-2000:] + err[-3000:]
  assert "stopped: SIGTERM received: training stopped after step" in err
  stopped = int(err.split("training stopped after step ")[1].split(";")[0])
  with Checkpointer(wd / "tokenizer.partial" / "checkpoints") as ck:
    assert 6 <= stopped < 400 and stopped in ck.all_steps()
  again = subprocess.run([sys.executable, "-m", "wmdagger_jax.train", *args], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=1200)
  assert again.returncode == 0, again.stderr[-3000:]
  assert "[tokenizer] resuming" in again.stdout
  steps = [r["step"] for r in pipeline.wm_metrics.read_metrics(wd / "logs", "tokenizer") if "step" in r]
  assert steps[-1] == 400 and min(s for s in steps if s > stopped) == stopped + 2 - stopped % 2
