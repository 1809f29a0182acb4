"""The main comparison on each task of the sim (the paper's Tasks 1-4).

  python -m wmdagger_jax.sweep --sweep sweeps/tasks:gpu --workdir runs/tasks_gpu

Each task's cell starts from that task's own config (`bases`: its name, episode length, ...), then
the overrides; the base run (WORKDIR) is push's. pick_place_unseen is the paper's unseen-object
column: pick_place trained on its seen objects (the pick_place cell's stages, linked) and evaluated on
the unseen ones (eval.objects=unseen): only its evaluation runs anew.
"""

import ml_collections

from wmdagger_jax import config as wm_config
from wmdagger_jax.sim import tasks as sim_tasks


def get_config(arg=None):
  variant = wm_config.parse_variant(arg)
  c = ml_collections.ConfigDict()
  c.base = "push"  # a packaged config (wmdagger_jax/configs/push.py) or a file path
  c.variant = variant
  c.axis = "task"
  c.key = "sim.task"
  tasks = tuple(sim_tasks.TASKS)
  c.points = tasks[:tasks.index("pick_place") + 1] + ("pick_place_unseen",) + tasks[tasks.index("pick_place") + 1:]
  # the packaged config of each task (wmdagger_jax/configs/)
  c.bases = {**{task: task for task in tasks}, "pick_place_unseen": "pick_place"}
  c.settings = {"pick_place_unseen": {"sim": {"task": "pick_place"}, "eval": {"objects": "unseen"}}}
  # w/o Filter beside the paper's WM-DAgger: on 5-shot push the paper's filter cost 16.8 of the 19.9
  # points the world model's clips gave (RESULTS.md, 2026-12-20); one more policy a cell (about 45 s on a GPU)
  c.overrides = {"eval": {"methods": "bc,dmd,wm_dagger,wm_dagger_no_filter" if variant == "gpu" else "bc,wm_dagger"}}
  return c
