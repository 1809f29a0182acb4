"""Classic DAgger (Ross et al. 2011) with the scripted expert playing the human: the upper bound that
WM-DAgger approximates without a human in the loop.

Round r = 1..R (R = policy.dagger_rounds): the policy of round r-1 (round 0: behaviour cloning on D)
acts in `policy.dagger_episodes` fresh episodes (initial states from seeds disjoint from eval.seed's);
at every visited state the task's privileged expert labels the action it would command there
(`task.expert_act`, noise-free; its phase read from the state where the task offers
`task.expert_phase`, see `expert_label_fn`). The visited observations with the
expert's labels are aggregated, D_agg = D ∪ relabelled rollouts, and a fresh policy is trained on
D_agg. Every label is counted: the report states how many expert labels DAgger used.

Episodes are cut `TAIL` steps after the first success; failures keep every step. Source "expert"
(the labels are the expert's), meta {"dagger_round", "policy_success"}.
"""

from __future__ import annotations

import pathlib

import jax
import numpy as np

from wmdagger_jax import geometry
from wmdagger_jax.data import episodes as wm_episodes
from wmdagger_jax.methods import dagger_oracle
from wmdagger_jax.sim import env as sim_env
from wmdagger_jax.sim import expert as sim_expert
from wmdagger_jax.sim import rollout as sim_rollout
from wmdagger_jax.training import policy as policy_lib

TAIL = 3
ROUNDS_DIR = dagger_oracle.ROUNDS_DIR  # policy/<ROUNDS_DIR>/round_<r>/: the intermediate policies


def expert_label_fn(task):
  """`label(env, state, es) -> (action [8], es)`: the expert's action at a state the *policy* reached.

  A task whose expert is a phase machine advanced by its own progress (push: approach, descend,
  push; pick_place / insert: approach, descend, close, lift, carry, ..., open) offers
  `expert_phase(env, state, es)`, the phase that fits the state alone; the labeller sets it before
  every label, so the label is what the expert would do from here rather than from where its own
  plan stalled or moved on. Measured (tests/baselines/test_dagger.py, slow): on push, with the
  history-tracked phase a labeller beside a noisy expert stayed in its approach phase while the arm
  was pushing; with the inferred phase it agrees with the actor's. On pick_place and insert the
  inferred phase also goes back to the approach when the object leaves the fingers, where the
  history-tracked expert carries nothing to the goal. A task without `expert_phase` (fold: its arc
  is a history of its own) keeps the history-tracked phase; the method refuses such a task
  (`sim.tasks.TaskInfo.state_labeller`)."""
  phase_of = getattr(task, "expert_phase", None)
  if phase_of is None:
    return task.expert_act

  def label(env, state, es):
    return task.expert_act(env, state, dict(es, phase=phase_of(env, state, es)))
  return label


def make_labelled_rollout(env, policy, *, execute_steps: int, max_steps: int):
  """jit(fn(keys [B], rng) -> {"image" [B, T, H, W, 3], "pose" [B, T, 7], "gripper" [B, T], "label"
  [B, T, 8] (the expert's action at each visited state), "success" bool [B, T] (after step t)}).

  `sim.rollout.closed_loop` of the batch: the policy's chunk is re-planned every `execute_steps`
  steps, as in evaluation, and the expert labels every state before the policy's action is applied."""
  n_plans = -(-max_steps // execute_steps)
  no_noise = {"waypoint": 0.0, "timing": 0.0}
  label_fn = expert_label_fn(env.task)

  def run(keys, rng):
    s = jax.vmap(env.reset)(keys)
    es = jax.vmap(lambda k, st: env.task.expert_init(env, k, st, no_noise))(keys, s)

    def plan(s, es, i):
      return policy(s.obs["image"], s.obs["pose"], gripper=s.obs["gripper"], rng=jax.random.fold_in(rng, i)), es

    def act(s, es, chunk, j, t):
      label, es = jax.vmap(lambda st, e: label_fn(env, st, e))(s, es)
      rec = {"image": s.obs["image"], "pose": s.obs["pose"], "gripper": s.obs["gripper"], "label": label}
      return chunk[:, j], es, rec

    def after(s, new, es, t):
      return new, es, {"success": new.info["success"]}

    _, _, recs = sim_rollout.closed_loop(jax.vmap(env.step), s, es, plan=plan, act=act, after=after,
                                         num_plans=n_plans, steps_per_plan=execute_steps)
    return sim_rollout.time_major_to_batch(recs, max_steps)

  return jax.jit(run)


def relabelled_episodes(env, traj: dict, round_index: int) -> list[dict]:
  """Episodes (docs/DESIGN.md) of one batch of labelled rollouts (numpy); a rollout whose simulation
  diverged (non-finite pose / gripper / label; BENCHMARKS.md) is left out, and collect_round
  counts it."""
  cam = geometry.camera_to_dict(env.camera)
  fs = sim_expert.first_success(traj["success"])
  T = traj["label"].shape[1]
  eps = []
  for b in range(len(fs)):
    end = T if fs[b] < 0 else min(T, fs[b] + 1 + TAIL)
    action = np.asarray(traj["label"][b, :end], np.float32).copy()
    action[:, 3:7] /= np.linalg.norm(action[:, 3:7], axis=-1, keepdims=True)
    action[:, 7] = np.clip(action[:, 7], 0.0, 1.0)
    eps.append({"image": np.asarray(traj["image"][b, :end], np.uint8),
                "pose": np.asarray(traj["pose"][b, :end], np.float32),
                "gripper": np.asarray(traj["gripper"][b, :end], np.float32), "action": action,
                "task": env.task.name, "source": "expert", "camera": cam,
                "hand_eye": np.asarray(env.hand_eye, np.float32),
                "meta": {"dagger_round": int(round_index), "policy_success": bool(fs[b] >= 0)}})
  return [ep for ep in eps if wm_episodes.is_finite(ep)]


def collect_round(env, policy, config, round_index: int) -> list[dict]:
  """policy.dagger_episodes relabelled rollouts of `policy` (seeds disjoint from the evaluation's),
  less those whose simulation diverged."""
  pc, e = config.policy, config.eval
  n = pc.dagger_episodes
  bs = sim_expert.safe_batch(min(e.batch_size, n))  # CPU: <= 8 envs per call (XLA:CPU deadlock)
  fn = make_labelled_rollout(env, policy, execute_steps=policy.execute_steps, max_steps=env.max_episode_steps)
  base = jax.random.fold_in(jax.random.PRNGKey(config.seed), 7_000 + round_index)  # never eval.seed's keys
  reset_base, policy_base = jax.random.fold_in(base, 0), jax.random.fold_in(base, 1)  # fold_in data is uint32
  out = []
  for start in range(0, n, bs):
    keys = jax.random.split(jax.random.fold_in(reset_base, start), bs)
    traj = jax.tree.map(np.asarray, fn(keys, jax.random.fold_in(policy_base, start)))
    out += relabelled_episodes(env, jax.tree.map(lambda x: x[:min(bs, n - start)], traj), round_index)
  return out


def training_set(inputs) -> tuple[list[dict], dict]:
  """D_agg after policy.dagger_rounds rounds (the policy stage trains the final dagger_oracle policy
  on it); inputs: methods.Inputs. Round r's policy goes to out_dir/dagger_rounds/round_<r>/ (round
  0 is the bc policy when the stage trained it already)."""
  config, out_dir = inputs.config, pathlib.Path(inputs.out_dir)
  demos = inputs.demos
  rounds = config.policy.dagger_rounds
  root = out_dir / ROUNDS_DIR
  env = sim_env.make_env(config.sim, render=True)
  data, labels, per_round = list(demos), 0, []
  for r in range(rounds):
    bc = out_dir / "bc"
    pdir = bc if r == 0 and (bc / policy_lib.META_FILE).exists() else root / f"round_{r}"
    if not (pdir / policy_lib.META_FILE).exists():
      policy_lib.train_policy(data, pdir, config, seed=config.seed,
                              log=lambda s, v, r=r: inputs.log(f"policy.dagger_round{r}", s, v),
                              progress=inputs.progress, tokenizer_dir=inputs.tokenizer_dir)
    policy = policy_lib.load_policy(pdir)
    new = collect_round(env, policy, config, r + 1)
    n_labels = int(sum(len(ep["action"]) for ep in new))
    labels += n_labels
    per_round.append({"round": r + 1, "episodes": len(new), "labels": n_labels,
                      "diverged": config.policy.dagger_episodes - len(new),
                      "policy_success_rate": float(np.mean([ep["meta"]["policy_success"] for ep in new]))})
    data += new
  return data, inputs.facts(expert_labels=labels, rounds=rounds, per_round=per_round)
