# The no-argument `python train.py`: COMBO PnF-Qgrad on PointMaze UMaze, small enough for a few minutes on 2 CPU cores
# (dataset generation, dynamics fitting and policy training take about a minute each). It shows the whole
# pipeline, not the paper's score: for that use zoo_configs/combo_pnf.yml (`--env pointmaze-umaze-v0`).
pointmaze-umaze-v0:
  n_timesteps: 10000
  policy: MlpPolicy
  dataset: pointmaze-umaze-v0
  dataset_steps: 50000
  policy_kwargs: "dict(net_arch=[128, 128])"
  batch_size: 128
  cql_n_actions: 4
  cql_weight: 1.0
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
