"""The paper's Table 3 (20-shot pushing): WM-DAgger vs w/o play data, w/o filter, w/o direction
constraint, with BC, DMD-style and the oracles for reference. A run config, not a sweep: the
ablations are methods of one run, and the policy stage runs the no_dir / no_play syntheses as nested
pipelines that share this run's collect/tokenizer (and, for no_dir, world model).

  python -m wmdagger_jax.train --config sweeps/push_ablations:gpu --workdir runs/push_gpu_ablations
"""

from wmdagger_jax import config as wm_config


def get_config(arg=None):
  variant = wm_config.parse_variant(arg)
  c = wm_config.base_config("push", variant)
  c.name = "push_ablations"
  c.eval.methods = ("bc,wm_dagger,wm_dagger_no_filter,wm_dagger_no_dir,wm_dagger_no_play,oracle_wm"
                    + (",dmd,dagger_oracle" if variant == "gpu" else ""))
  if variant == "gpu":
    c.data.num_demos = 20
  return c
