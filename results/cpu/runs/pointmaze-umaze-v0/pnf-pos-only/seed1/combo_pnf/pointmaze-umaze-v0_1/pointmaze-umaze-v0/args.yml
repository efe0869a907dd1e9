!!python/object/apply:collections.OrderedDict
- - - algo
    - combo_pnf
  - - conf_file
    - /work/main/zoo_configs/combo_pnf.yml
  - - device
    - cpu
  - - env
    - pointmaze-umaze-v0
  - - env_kwargs
    - null
  - - eval_env_kwargs
    - null
  - - eval_episodes
    - 10
  - - eval_freq
    - 10000
  - - gym_packages
    - []
  - - hyperparams
    - actor_learning_rate: 0.0003
      batch_size: 128
      callback:
      - sb3_pnf.training.callbacks.DatasetQCallback
      - sb3_pnf.training.callbacks.DynamicsDiagnosticsCallback
      - sb3_pnf.study.progress.ProgressFileCallback:
          path: results/cpu/state/pointmaze-umaze-v0__pnf-pos-only__seed1.progress.json
          total_timesteps: 60000
      cql_n_actions: 4
      cql_weight: 0.5
      dataset_steps: 200000
      delta_max: 0.001
      dynamics: results/cpu/dynamics/pointmaze-umaze-v0-seed1-f40e1c75e2.pt
      dynamics_kwargs:
        hidden_sizes:
        - 200
        - 200
        - 200
        weight_decays:
        - 2.5e-05
        - 5.0e-05
        - 7.5e-05
        - 0.0001
      dynamics_max_epochs: 50
      f_aug: 0.5
      learning_rate: 0.001
      n_steps: 4
      policy_kwargs:
        net_arch:
        - 128
        - 128
        use_sde: false
      rollout_batch_size: 5000
      sign: positive
  - - log_folder
    - results/cpu/runs/pointmaze-umaze-v0/pnf-pos-only/seed1
  - - log_interval
    - 1000
  - - max_total_trials
    - null
  - - n_eval_envs
    - 1
  - - n_evaluations
    - null
  - - n_jobs
    - 1
  - - n_startup_trials
    - 10
  - - n_timesteps
    - 60000
  - - n_trials
    - 500
  - - no_optim_plots
    - false
  - - num_threads
    - 1
  - - optimization_log_path
    - null
  - - optimize_hyperparameters
    - false
  - - progress
    - false
  - - pruner
    - median
  - - sampler
    - tpe
  - - save_freq
    - 5000
  - - save_replay_buffer
    - false
  - - seed
    - 1
  - - storage
    - null
  - - study_name
    - null
  - - tensorboard_log
    - ''
  - - track
    - false
  - - trained_agent
    - ''
  - - trial_id
    - null
  - - truncate_last_trajectory
    - true
  - - uuid
    - false
  - - vec_env
    - dummy
  - - verbose
    - 1
  - - wandb_entity
    - null
  - - wandb_group
    - null
  - - wandb_project_name
    - sb3
  - - wandb_tags
    - []
