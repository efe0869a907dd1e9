!!python/object/apply:collections.OrderedDict
- - - actor_learning_rate
    - 0.0003
  - - batch_size
    - 128
  - - callback
    - - sb3_pnf.training.callbacks.DatasetQCallback
      - sb3_pnf.training.callbacks.DynamicsDiagnosticsCallback
      - sb3_pnf.study.progress.ProgressFileCallback:
          every: 250
          path: /tmp/sb3_pnf-scratch/d5268f7d631606ed/jobs/pointmaze-umaze-v0__combo__seed300/run.progress.json
          total_timesteps: 500000
  - - cql_n_actions
    - 4
  - - cql_weight
    - 0.5
  - - dataset
    - pointmaze-umaze-v0
  - - dynamics
    - /tmp/sb3_pnf-scratch/d5268f7d631606ed/dynamics/pointmaze-umaze-v0-seed300-c60bbbfa29-da05d1c9ba50f15d.pt
  - - dynamics_kwargs
    - hidden_sizes:
      - 200
      - 200
      - 200
      weight_decays:
      - 2.5e-05
      - 5.0e-05
      - 7.5e-05
      - 0.0001
  - - dynamics_max_epochs
    - 30
  - - learning_rate
    - 0.001
  - - n_timesteps
    - 1000000
  - - policy
    - MlpPolicy
  - - policy_kwargs
    - net_arch:
      - 128
      - 128
      use_sde: false
  - - rollout_batch_size
    - 5000
  - - rollout_length
    - 5
