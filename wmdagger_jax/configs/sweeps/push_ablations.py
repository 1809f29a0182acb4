"""The paper's Table 3 (20-shot pushing): WM-DAgger vs w/o play data, w/o filter, w/o direction
constraint, with BC, DMD-style and the oracles for reference. A run config, not a sweep: the
ablations are methods of one run, and the policy stage runs the no_dir / no_play syntheses as nested
pipelines that share this run's collect/tokenizer (and, for no_dir, world model).

  python -m wmdagger_jax.train --config sweeps/push_ablations:gpu --workdir runs/push_gpu_ablations
"""

from wmdagger_jax import config as wm_config


def get_config(arg=None):
  c = wm_config.base_config()
  c.name = "push_ablations"
  c.sim.task = "push"
  variant = (arg or "gpu").strip()
  if variant not in ("tiny", "gpu"):
    raise ValueError(f"unknown config variant {variant!r}; expected 'tiny' or 'gpu'")
  if variant == "tiny":
    wm_config.apply_tiny(c)
  c.eval.methods = ("bc,wm_dagger,wm_dagger_no_filter,wm_dagger_no_dir,wm_dagger_no_play,oracle_wm"
                    + (",dmd,dagger_oracle" if variant == "gpu" else ""))
  if variant == "gpu":
    c.data.num_demos = 20
  return wm_config.get_variant(c, "gpu") if variant == "gpu" else (c.lock() or c)
