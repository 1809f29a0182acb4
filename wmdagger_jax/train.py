"""Command line: `python -m wmdagger_jax.train --config configs/push.py:tiny [--workdir DIR]`.

Intentionally thin: flags -> config -> pipeline.run(config, workdir). Everything else is in libraries
that tests and notebooks import.
"""

import sys

from absl import app, flags, logging
from ml_collections import config_flags

from wmdagger_jax import config as wm_config
from wmdagger_jax import pipeline

_CONFIG = config_flags.DEFINE_config_file("config", None, "Config file, e.g. configs/push.py:tiny.",
                                          lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Run directory (default: runs/<name>_<variant>).")
flags.mark_flag_as_required("config")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  if not flags.FLAGS["verbosity"].present:
    logging.set_verbosity(logging.WARNING)  # orbax/absl INFO lines would bury the progress bars
  config = _CONFIG.value
  try:
    wm_config.validate_config(config)
  except wm_config.ConfigError as e:
    raise app.UsageError(str(e)) from None
  from wmdagger_jax import parallel  # multi-host initialisation before any device is touched
  parallel.initialize()
  workdir = _WORKDIR.value or pipeline.default_workdir(config)
  from wmdagger_jax.training import checkpoint, loop
  try:
    results = pipeline.run(config, workdir)
  except pipeline.StageError as e:
    raise app.UsageError(str(e)) from None
  except loop.TrainingInterrupted as e:  # SIGTERM/SIGINT: checkpointed, the rerun resumes
    sys.exit(_stopped(str(e), 128 + e.signum))
  except checkpoint.CheckpointWriteError as e:  # disk full: one line, not orbax's tracebacks
    sys.exit(_stopped(str(e), 1))
  print("pipeline:", ", ".join(f"{k}={v}" for k, v in results.items()))


def _stopped(message: str, code: int) -> int:
  print(f"stopped: {message}", file=sys.stderr)
  return code


if __name__ == "__main__":
  app.run(main)
