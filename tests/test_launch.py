"""launch/local_multiprocess.sh: its exit status reports the processes' (issue 16)."""

import os
import pathlib
import subprocess

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "launch" / "local_multiprocess.sh"


def _launch(n, command, tmp_path):
  env = dict(os.environ, LOG_DIR=str(tmp_path / "logs"))
  return subprocess.run(["bash", str(SCRIPT), str(n), "--", "bash", "-c", command], env=env, capture_output=True,
                        text=True, timeout=60)


def test_exit_status_names_the_failing_process(tmp_path):
  ok = _launch(3, 'echo "process $WMDAGGER_PROCESS_ID of $WMDAGGER_NUM_PROCESSES"', tmp_path)
  assert ok.returncode == 0 and ok.stderr == "", ok.stderr
  assert (tmp_path / "logs" / "process_2.log").read_text() == "process 2 of 3\n"
  bad = _launch(3, '[ "$WMDAGGER_PROCESS_ID" = 1 ] && exit 3; [ "$WMDAGGER_PROCESS_ID" = 2 ] && exit 5; exit 0',
                tmp_path)
  assert bad.returncode == 3, (bad.returncode, bad.stderr)
  assert "process 1 (pid " in bad.stderr and "exited with 3" in bad.stderr and "exited with 5" in bad.stderr
  assert "process 0" not in bad.stderr


def _wheel(path, files):
  import zipfile
  with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
    for name, text in files.items():
      z.writestr(name, text)


def test_pack_site_unpacks_every_wheel_into_one_archive(tmp_path):
  """launch/pack_site.py: the archive holds every wheel's files at the site folder's root, as pip
  --target lays them out; a wheel with a .data/ folder, a non-wheel and an empty folder are refused
  naming the file, and an existing archive is left whole."""
  import tarfile
  script = ROOT / "launch" / "pack_site.py"
  wheels = tmp_path / "wheels"
  wheels.mkdir()
  a = {"pkg_a/__init__.py": "A = 1\n", "pkg_a-1.0.dist-info/METADATA": "Name: pkg-a\n"}
  b = {"pkg_b/sub/mod.py": "B = 2\n", "pkg_b-2.0.dist-info/RECORD": "", "top.py": "x = 3\n"}
  _wheel(wheels / "pkg_a-1.0-py3-none-any.whl", a)
  _wheel(wheels / "pkg_b-2.0-py3-none-any.whl", b)
  out = tmp_path / "build" / "site.tar.xz"  # its folder made as it is written
  run = lambda *args: subprocess.run(["python3", str(script), *map(str, args)], capture_output=True, text=True, timeout=60)  # noqa: E731
  r = run(wheels, out)
  assert r.returncode == 0 and "2 wheels" in r.stdout, r.stderr
  with tarfile.open(out) as t:
    t.extractall(tmp_path / "site", filter="data")
  got = {str(p.relative_to(tmp_path / "site")): p.read_text() for p in (tmp_path / "site").rglob("*") if p.is_file()}
  assert got == {**a, **b}
  before = out.read_bytes()
  _wheel(wheels / "pkg_c-1.0-py3-none-any.whl", {"pkg_c-1.0.data/scripts/run": "#!/bin/sh\n"})
  r = run(wheels, out)
  assert r.returncode == 2 and "pkg_c-1.0-py3-none-any.whl has pkg_c-1.0.data/" in r.stderr
  (wheels / "pkg_c-1.0-py3-none-any.whl").write_text("not a zip")
  r = run(wheels, out)
  assert r.returncode == 2 and "is not a wheel" in r.stderr
  assert out.read_bytes() == before and not list(out.parent.glob("*.part"))
  r = run(tmp_path / "empty_nowhere", out)
  assert r.returncode == 2 and "is not a folder of wheels" in r.stderr
