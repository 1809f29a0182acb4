"""WM-DAgger data aggregation: corrective action synthesis, batched world-model rollout, consistency filter.

  corrective  plans of 2k-step deviation + recovery actions around expert pivots (pure jnp)
  rollout     the batched, sharded world-model rollout of those plans
  filtering   the consistency-guided filter (embedding cosine similarity of terminal vs real frame)
"""
