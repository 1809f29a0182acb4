"""One process of the multi-host check (tests/test_multihost.py): a few world-model training steps
and a sharded synthesis call, on a global batch that every process builds the same way but feeds only
its own rows of (parallel.shard_batch). Process 0 writes the losses, a slice of the parameters and
the synthesised frames to the JSON file named by argv[1].

  python tests/helpers/multihost_worker.py out.json                                   # one process
  NUM_DEVICES=1 launch/local_multiprocess.sh 2 -- python tests/helpers/multihost_worker.py out.json
"""

import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from wmdagger_jax import parallel  # noqa: E402

parallel.initialize()  # jax.distributed when WMDAGGER_* say so; nothing on one process

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402

import synthetic_plane as sp  # noqa: E402
from wmdagger_jax.aggregation.rollout import BatchedRollout  # noqa: E402
from wmdagger_jax.models.dit import DiTSpec, VideoDiT  # noqa: E402
from wmdagger_jax.models.tokenizer import LatentStats, TokenizerSpec  # noqa: E402
from wmdagger_jax.models.world_model import WorldModel, WorldModelSpec, flow_training_loss  # noqa: E402
from wmdagger_jax.training.state import create_train_state, make_optimizer  # noqa: E402
from wmdagger_jax.training.steps import make_train_step  # noqa: E402

GLOBAL_BATCH = 8


def local_rows(x):
  """This process's rows of a global batch (contiguous slices, process order)."""
  n = jax.process_count()
  per = len(x) // n
  return x[jax.process_index() * per:(jax.process_index() + 1) * per]


def first_shard(x):
  return np.asarray(x.addressable_data(0))


def world_model_setup():
  """A tiny world model (16 px, 1 context + 2 target frames) on the synthetic plane camera."""
  tok = TokenizerSpec(4, 4, 8)
  dit_spec = DiTSpec(latent_channels=4, latent_hw=(4, 4), num_frames=3, patch_size=2, hidden_size=32, depth=1,
                     num_heads=2)
  wm = WorldModel(WorldModelSpec(1, 2, (16, 16), tok, dit_spec), LatentStats.identity(4), np.ones(7))
  return wm, dit_spec, sp.make_camera(16), jnp.eye(4)


def train_steps(mesh, num_steps=3):
  """`num_steps` jitted world-model train steps on a fixed global batch of 8, split over `mesh`;
  returns (losses, first 16 parameters of the first leaf)."""
  wm, dit_spec, cam, he = world_model_setup()
  graphdef, params = nnx.split(VideoDiT(dit_spec, rngs=nnx.Rngs(0)), nnx.Param)

  def loss_fn(p, batch, rng):
    cond = wm.scaled_conditions(batch["actions"], cam, he)
    return flow_training_loss(nnx.merge(graphdef, p), batch["latents"], cond, rng, context_frames=1)

  opt, _ = make_optimizer(1e-3, 10, 1)
  rep = parallel.replicated(mesh)
  step = make_train_step(loss_fn, opt, state_sharding=rep)
  state = jax.device_put(create_train_state(params, opt), rep)
  r = np.random.default_rng(0)
  poses = np.stack([sp.random_walk(r, 3) for _ in range(GLOBAL_BATCH)])
  batch = {"latents": r.normal(size=(GLOBAL_BATCH, 3, 4, 4, 4)).astype(np.float32),
           "actions": np.concatenate([poses, np.ones((GLOBAL_BATCH, 3, 1), np.float32)], -1)}
  batch = parallel.shard_batch(jax.tree.map(local_rows, batch), mesh)
  assert batch["latents"].shape[0] == GLOBAL_BATCH
  assert len(batch["latents"].sharding.device_set) == mesh.devices.size
  losses = []
  for _ in range(num_steps):
    state, metrics = step(state, batch, jax.random.key(1))
    losses.append(float(first_shard(metrics["loss"])))
  return losses, first_shard(jax.tree.leaves(state.params)[0]).ravel()[:16].tolist()


def main(out_path):
  mesh = parallel.make_mesh()
  losses, w = train_steps(mesh)
  wm, _, cam, he = world_model_setup()
  r = np.random.default_rng(1)

  # Sharded synthesis: every process passes the full plan; BatchedRollout feeds each its slice.
  wm_params = wm.init_params(jax.random.key(2))
  rollout = BatchedRollout(wm, wm_params, cam, he, batch_size=4, num_steps=2, sampler="euler", mesh=mesh)
  ctx = r.integers(0, 256, (6, 1, 16, 16, 3), dtype=np.uint8)
  acts = np.concatenate([np.stack([sp.random_walk(r, 5) for _ in range(6)]), np.ones((6, 5, 1), np.float32)], -1)
  frames = rollout(ctx, acts, jax.random.key(3))
  if jax.process_index() == 0:
    pathlib.Path(out_path).write_text(json.dumps({
        "process_count": jax.process_count(), "device_count": jax.device_count(), "losses": losses, "w": w,
        "frames_shape": list(frames.shape), "frames": frames.astype(np.int64).ravel()[::97].tolist(),
        "frames_sum": int(frames.astype(np.int64).sum())}))


if __name__ == "__main__":
  main(sys.argv[1])
