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
          path: /tmp/sb3_pnf-scratch/9656cc8aca97b44d/jobs/pointmaze-umaze-v0__perturb-only__seed4/run.progress.json
          total_timesteps: 100000
  - - cql_n_actions
    - 4
  - - cql_weight
    - 0.5
  - - dataset
    - pointmaze-umaze-v0
  - - delta_max
    - 0.5
  - - dynamics
    - /tmp/sb3_pnf-scratch/9656cc8aca97b44d/dynamics/pointmaze-umaze-v0-seed4-c60bbbfa29-ce77165cb8cb66d6.pt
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
  - - f_aug
    - 0.5
  - - learning_rate
    - 0.001
  - - n_steps
    - 4
  - - n_timesteps
    - 1000000
  - - perturbation
    - qgrad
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
  - - use_filter
    - false
