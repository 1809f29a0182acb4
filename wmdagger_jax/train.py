"""Command line: `python -m wmdagger_jax.train --config push:tiny [--config.KEY=VALUE ...] [--workdir DIR]`.

Intentionally thin: arguments -> config (`cli.parse_run_args`) -> pipeline.run(config, workdir).
Everything else is in libraries that tests and notebooks import. `--help` lists the packaged configs,
tasks, variants, stages and methods. The process-wide XLA flag (parallel.configure_xla) is set here,
once the command line is accepted and before JAX starts; JAX itself is imported only then, so that a
wrong command line fails in about a second.

Exit status: 0 done (or --help, --print_config); 2 a command-line, config or run-directory error,
printed as `error: ...` on stderr before any device work (one line for config errors); 128 + the
signal after SIGTERM/SIGINT stopped a training stage (checkpointed: the same command resumes) and 1
after a full disk, each printed as `stopped: ...`; anything else is a failure inside a stage and keeps
its traceback.
"""

from __future__ import annotations

import pathlib
import sys

from absl import logging

from wmdagger_jax import cli
from wmdagger_jax import pipeline


def main(argv: list[str] | None = None) -> int:
  """Runs the command line `argv` (program name first; default sys.argv); returns the exit status."""
  argv = sys.argv if argv is None else list(argv)
  try:
    args = cli.parse_run_args(argv[1:])
  except cli.UsageError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  if args.help:
    print(cli.help_text())
    return 0
  if args.print_config:
    print(cli.config_json(args.config))
    return 0
  # orbax/absl INFO lines would bury the progress bars
  logging.set_verbosity(logging.WARNING if args.verbosity is None else args.verbosity)
  from wmdagger_jax import parallel  # lazy: JAX, which the command line's errors (above) must not wait for
  from wmdagger_jax.training import checkpoint, loop  # lazy: the same
  parallel.configure_xla()  # the one process-wide side effect, before JAX starts its backends
  try:
    parallel.initialize()
  except ValueError as e:  # an incomplete multi-process environment, named by parallel
    print(f"error: {e}", file=sys.stderr)
    return 2
  workdir = pathlib.Path(args.workdir) if args.workdir else pipeline.default_workdir(args.config)
  try:
    results = pipeline.run(args.config, workdir)
  except pipeline.StageError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  except loop.TrainingInterrupted as e:  # SIGTERM/SIGINT: checkpointed, the rerun resumes
    return _stopped(str(e), 128 + e.signum)
  except checkpoint.CheckpointWriteError as e:  # disk full: one line, not orbax's tracebacks
    return _stopped(str(e), 1)
  print("pipeline:", ", ".join(f"{k}={v}" for k, v in results.items()))
  return 0


def _stopped(message: str, code: int) -> int:
  print(f"stopped: {message}", file=sys.stderr)
  return code


if __name__ == "__main__":
  sys.exit(main())
