"""WM-DAgger data aggregation: corrective action synthesis, batched world-model rollout, consistency filter.

  corrective  plans of 2k-step deviation + recovery actions around expert pivots (pure jnp); `Plan`
  rollout     the batched, sharded world-model rollout of those plans; the simulator's replay; shards
  synthesis   the synthesize step: plan (or reload) and roll out every shard, into a directory
  filtering   the consistency-guided filter (embedding cosine similarity of terminal vs real frame)
  virtual     D_virtual (the kept clips' recovery phases) and the filter applied to a synthesis
  fidelity    the filter's evaluation against the simulator's ground truth
  objects     where the scene's coloured objects are in generated frames against the simulator's
  benchmark   timing of synthesis + filtering for a config (`python -m wmdagger_jax.aggregation.benchmark`)
"""
