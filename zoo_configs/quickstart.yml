# The no-argument `python train.py`: COMBO PnF-Qgrad on PointMaze UMaze, end to end (dataset generation included)
# in under 10 minutes on 2 CPU cores, with seed 0 (measured score and time: BENCHMARKS.md, benchmarks/quickstart.py).
# Smaller networks and batches than zoo_configs/combo_pnf.yml so that 40 000 gradient steps fit in 10 minutes; faster learning
# rates and cql_weight 0.5 because the run is short (measured against the defaults: 35 vs 40 after 30 000 steps).
pointmaze-umaze-v0:
  n_timesteps: 40000
  policy: MlpPolicy
  dataset: pointmaze-umaze-v0
  dataset_steps: 50000
  policy_kwargs: "dict(net_arch=[128, 128])"
  batch_size: 128
  learning_rate: 0.001
  # Cosine-annealed to 0 over the run, as OfflineRL-Kit anneals COMBO's actor: with the learned reward the three
  # quick-start seeds ended within 1.1 of each other (43.1 / 42.0 / 43.1) instead of 39.2 to 47.5 with a constant
  # 0.0003; with reward_fn: auto below they score 56.1 / 57.2 / 44.3 (BENCHMARKS.md, "The quick start").
  actor_learning_rate: cos_0.0003
  # The maze's own sparse reward for the model rollouts, computed from the predicted next state, instead of COMBO's
  # learned reward (docs/fidelity.md, "Rollout rewards"): the data never shows a ball at rest on its goal, so the
  # learned reward there is about 0 and the learned policies swing through the goal (BENCHMARKS.md).
  reward_fn: auto
  cql_n_actions: 4
  cql_weight: 0.5
  rollout_length: 5
  rollout_batch_size: 5000
  dynamics_kwargs:
    hidden_sizes: [64, 64, 64]
    weight_decays: [2.5e-5, 5.0e-5, 7.5e-5, 1.0e-4]
  dynamics_max_epochs: 15
  f_aug: 0.5
  n_steps: 4
  delta_max: 0.001
  callback:
    - sb3_pnf.training.callbacks.DatasetQCallback
    - sb3_pnf.training.callbacks.DynamicsDiagnosticsCallback
