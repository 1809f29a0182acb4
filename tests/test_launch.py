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
