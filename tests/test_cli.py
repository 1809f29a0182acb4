"""The command line and the packaged configs: every bad command line gives one line and exit 2 before
any JAX work; --help and --print_config exit 0; names, paths and the repository's configs/ shims load
the same configs; overrides keep the field's type; DIR/config.json holds the resolved config.

The CLI runs in-process (`train.main(argv)` returns the exit status) except for two subprocess checks
of the real `python -m` entry points, from a directory outside the repository.
"""

import json
import os
import pathlib
import subprocess
import sys

import pytest

from wmdagger_jax import cli
from wmdagger_jax import config as wm_config
from wmdagger_jax import configs as wm_configs
from wmdagger_jax import methods
from wmdagger_jax import pipeline, sweep, train
from wmdagger_jax.configs import push as push_config

ROOT = pathlib.Path(__file__).resolve().parents[1]


def run_cli(capsys, *args):
  rc = train.main(["wmdagger_jax.train", *args])
  out, err = capsys.readouterr()
  return rc, out, err


BAD = [
    (["--config", "push:tiny", "--config.policy.stepz=3"],
     "--config.policy.stepz: unknown config key policy.stepz (did you mean policy.steps?)"),
    (["--config", "push:tiny", "--config.polcy.steps=3"], "unknown config key polcy.steps (did you mean policy.steps?)"),
    (["--config", "push:tiny", "--config.policy.steps=abc"], "--config.policy.steps=abc: expected an integer (the default is 600)"),
    (["--config", "push:tiny", "--config.run.overwrite=maybe"], "--config.run.overwrite=maybe: expected true or false"),
    (["--config", "push:tiny", "--config.sim.image_size=(64,"], "--config.sim.image_size=(64,: expected a tuple"),
    (["--config", "push:tiny", "--config.policy.steps"], "--config.policy.steps needs a value: expected an integer"),
    (["--config", "push:tiny", "--config.policy=3"], "--config.policy: policy is a section, not a value"),
    (["--config", "push:tiny", "--config.policy.steps=0"], "invalid config: policy.steps=0 is invalid: expected a positive integer"),
    (["--config", "push:tiny", "--config.policy.execute_steps=99"], "invalid config: policy.execute_steps must be <= policy.horizon"),
    (["--config", "push:tiny", "--config.sim.task=pusj"], "sim.task='pusj' is invalid: expected one of 'push', 'pick_place', "
                                                         "'insert', 'fold' (did you mean 'push'?)"),
    (["--config", "push:tiny", "--config.filter.dinov2_weights=/no/such/model.safetensors"],
     "filter.dinov2_weights='/no/such/model.safetensors': no such file"),
    (["--config", "configs/nope.py"], "--config configs/nope.py: no such file 'configs/nope.py'"),
    (["--config", "psuh:tiny"], "no config file or packaged config named 'psuh'"),
    (["--config", "psuh:tiny"], "did you mean push:tiny?"),
    (["--config", "push:huge"], "--config push:huge: unknown config variant 'huge'; expected 'tiny' or 'gpu'"),
    (["--config"], "--config needs a value"),
    ([], "--config is required, e.g. --config push:tiny"),
    (["--config", "push:tiny", "--workdr", "x"], "unknown flag --workdr (did you mean --workdir?)"),
    (["--config", "push:tiny", "extra"], "unexpected argument 'extra'"),
    (["--config", "push:tiny", "--workdir"], "--workdir needs a value"),
]


@pytest.mark.parametrize("args,expected", BAD, ids=[" ".join(a) or "no-args" for a, _ in BAD])
def test_bad_command_line_is_one_line_and_exit_2(capsys, args, expected):
  rc, out, err = run_cli(capsys, *args)
  assert rc == 2 and out == ""
  lines = err.splitlines()
  assert len(lines) == 1 and lines[0].startswith("error: "), err
  assert expected in lines[0]


def test_bad_user_config_file_is_one_line(capsys, tmp_path):
  broken = tmp_path / "broken.py"
  broken.write_text("from wmdagger_jax import config as c\n\ndef get_config(arg=None):\n  return undefined_name\n")
  rc, _, err = run_cli(capsys, "--config", f"{broken}:tiny")
  assert rc == 2 and err.count("\n") == 1
  assert "get_config('tiny') failed: NameError: name 'undefined_name' is not defined (line 4 of broken.py)" in err
  (tmp_path / "nofn.py").write_text("x = 1\n")
  rc, _, err = run_cli(capsys, "--config", str(tmp_path / "nofn.py"))
  assert rc == 2 and err.count("\n") == 1 and "has no get_config(arg) function" in err
  (tmp_path / "syntax.py").write_text("def get_config(arg=None):\n  return (\n")
  rc, _, err = run_cli(capsys, "--config", str(tmp_path / "syntax.py"))
  assert rc == 2 and err.count("\n") == 1 and "the file failed to load: SyntaxError" in err and "line" in err
  # a config file returning a key the pipeline does not know: validation names it, with the close key
  (tmp_path / "extra.py").write_text(
      "from wmdagger_jax.configs import push\n\ndef get_config(arg=None):\n  c = push.get_config(arg)\n"
      "  c.unlock()\n  c.policy.horizn = 3\n  return c\n")
  rc, _, err = run_cli(capsys, "--config", f"{tmp_path / 'extra.py'}:tiny")
  assert rc == 2 and err.count("\n") == 1
  assert "unknown config key policy.horizn (did you mean policy.horizon?)" in err


def test_help_lists_tasks_variants_stages_methods(capsys):
  rc, out, err = run_cli(capsys, "--help")
  assert rc == 0 and err == ""
  for word in (*wm_config.TASKS, *wm_config.STAGES, *methods.names(), *wm_configs.RUN_CONFIGS, "tiny", "gpu"):
    assert word in out, word
  assert run_cli(capsys, "--config", "push:huge", "-h")[0] == 0  # help wins over a bad config


def test_print_config_is_the_resolved_config(capsys):
  rc, out, err = run_cli(capsys, "--config", "push:tiny", "--config.sim.image_size=(32,32)",
                         "--config.policy.horizon", "8", "--config.policy.execute_steps=4",
                         "--config.sim.fovy_deg=60", "--noconfig.run.progress", "--config.run.overwrite",
                         "--print_config")
  assert rc == 0 and err == ""
  expected = push_config.get_config("tiny")
  expected.sim.image_size, expected.policy.horizon, expected.policy.execute_steps = (32, 32), 8, 4
  expected.sim.fovy_deg, expected.run.progress, expected.run.overwrite = 60.0, False, True
  assert json.loads(out) == json.loads(json.dumps(expected.to_dict()))


def test_overrides_keep_the_field_type():
  args = cli.parse_run_args(["--config", "push:tiny", "--config.sim.image_size", "32,32", "--config.sim.fovy_deg=60",
                             "--config.run.overwrite=True", "--config.synthesis.workspace=sim",
                             "--config.policy.encoder_channels=(8, 16)", "--workdir=/tmp/x", "--verbosity", "1"])
  c = args.config
  assert c.sim.image_size == (32, 32) and isinstance(c.sim.image_size, tuple)
  assert c.sim.fovy_deg == 60.0 and isinstance(c.sim.fovy_deg, float)
  assert c.run.overwrite is True and c.policy.encoder_channels == (8, 16)
  assert args.workdir == "/tmp/x" and args.verbosity == 1 and not args.print_config
  # the last value given wins, as with absl flags
  assert cli.parse_run_args(["--config", "push:tiny", "--config.policy.steps=500", "--config.policy.steps=700"]).config.policy.steps == 700


def test_names_paths_and_shims_load_the_same_configs():
  for name in wm_configs.RUN_CONFIGS:
    for variant in wm_configs.VARIANTS:
      by_name = wm_configs.load(f"{name}:{variant}")
      by_path = wm_configs.load(f"{wm_configs.DIR / name}.py:{variant}")
      shim = wm_configs.load(f"{ROOT / 'configs' / name}.py:{variant}")  # the repository's configs/ folder
      assert by_name.to_dict() == by_path.to_dict() == shim.to_dict(), (name, variant)
      wm_config.validate_config(by_name)
      assert by_name.variant == variant
  assert wm_configs.load("push").variant == "gpu"  # no variant: get_config's default


def test_packaged_sweeps_resolve_their_base():
  for name in wm_configs.SWEEPS:
    for variant in wm_configs.VARIANTS:
      sw = wm_configs.load(f"{name}:{variant}", sweep=True)
      short = wm_configs.load(f"{name.split('/')[1]}:{variant}", sweep=True)  # "push_demos" finds sweeps/push_demos
      assert sw.to_dict() == short.to_dict()
      got, workdir, want_help, *_ = sweep.parse_sweep_args(["--sweep", f"{name}:{variant}", "--workdir", "/tmp/w"])
      assert got.to_dict() == sw.to_dict() and workdir == "/tmp/w" and not want_help
      base = sweep.base_config(sw)
      assert base.to_dict() == wm_configs.load(f"{sw.base}:{variant}").to_dict()
  with pytest.raises(cli.UsageError, match=r"did you mean sweeps/push_demos:tiny\?"):
    sweep.parse_sweep_args(["--sweep", "push_demoz:tiny"])


def test_config_json_is_written_before_the_stages(tmp_path):
  c = push_config.get_config("tiny")
  c.policy.steps = 123
  out = pipeline.run(c, tmp_path, specs={}, echo=lambda m: None)  # no stage built: nothing runs
  assert set(out.values()) <= {"not built", "not selected", "blocked"}
  saved = json.loads((tmp_path / "config.json").read_text())
  assert saved == json.loads(json.dumps(c.to_dict())) and saved["policy"]["steps"] == 123


def test_file_keys_are_checked_at_start(tmp_path):
  c = push_config.get_config("tiny")
  weights = tmp_path / "model.safetensors"
  c.filter.dinov2_weights = str(weights)
  with pytest.raises(wm_config.ConfigError, match="filter.dinov2_weights=.*: no such file"):
    wm_config.validate_config(c)
  weights.write_bytes(b"")
  wm_config.validate_config(c)  # exists: accepted (its content is read by the filter stage)


def test_entry_points_from_outside_the_repository(tmp_path):
  """The real `python -m` entry points, run where no configs/ folder is: one line, exit 2, no JAX."""
  env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
  code = ("import sys; from wmdagger_jax import train; rc = train.main(sys.argv); "
          "print('jax imported' if 'jax' in sys.modules else 'no jax'); sys.exit(rc)")
  r = subprocess.run([sys.executable, "-c", code, "--config", "push:tiny", "--config.policy.stepz=3"],
                     cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
  assert r.returncode == 2 and r.stdout.strip() == "no jax"
  assert r.stderr.splitlines() == ["error: --config.policy.stepz: unknown config key policy.stepz (did you mean policy.steps?)"]
  r = subprocess.run([sys.executable, "-m", "wmdagger_jax.train", "--help"], cwd=tmp_path, env=env,
                     capture_output=True, text=True, timeout=120)
  assert r.returncode == 0 and "pick_place" in r.stdout and r.stderr == ""


def test_config_error_keeps_each_problem():
  assert wm_config.ConfigError("one problem").problems == ["one problem"]
  e = wm_config.ConfigError(["a.b=1 is invalid", "c.d must be < e.f"])
  assert e.problems == ["a.b=1 is invalid", "c.d must be < e.f"] and str(e) == "invalid config:\n  a.b=1 is invalid\n  c.d must be < e.f"
