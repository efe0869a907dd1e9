# COMBO (Yu et al., 2021) on the tasks of the paper, in rl-baselines3-zoo's format:
#   python train.py --algo combo --env hopper-medium-replay-v0
#
# `n_timesteps` counts gradient steps (1000 epochs x 1000 steps, as OfflineRL-Kit's run_combo.py).
# `dataset` names the dataset:
#   * a task name (as here): the local Minari dataset generated with the D4RL recipe on first use
#     (`dataset_steps: N` / `dataset_seed: S` generate another size / seed under its own id);
#   * a Minari id once downloaded (e.g. D4RL/pointmaze/umaze-v2, D4RL/pen/human-v2, mujoco/hopper/medium-v0);
#   * a path to a D4RL .hdf5 or an .npz file.
# `cql_weight` / `rollout_length`: OfflineRL-Kit's suggested values where it publishes them (locomotion medium,
# medium-replay, medium-expert); elsewhere COMBO's default weight 1.0 with the env's usual horizon (walker2d: 1).
# The callbacks log the average dataset Q-value and the dynamics diagnostics at every --eval-freq into the run folder.

pointmaze-umaze-v0: &maze
  n_timesteps: 1000000
  policy: MlpPolicy
  dataset: pointmaze-umaze-v0
  cql_weight: 1.0
  rollout_length: 5
  callback: &diagnostics
    - sb3_pnf.training.callbacks.DatasetQCallback
    - sb3_pnf.training.callbacks.DynamicsDiagnosticsCallback
pointmaze-medium-v0:
  <<: *maze
  dataset: pointmaze-medium-v0
pointmaze-large-v0:
  <<: *maze
  dataset: pointmaze-large-v0

# Pen: `pen-human-v0` / `pen-cloned-v0` replay D4RL's demonstrations (generate them with
# `python -m sb3_pnf.data collect pen-human-v0 --demos pen-human-v1.hdf5`) or use Minari's D4RL/pen/*-v2.
pen-human-v0: &pen
  n_timesteps: 1000000
  policy: MlpPolicy
  dataset: pen-human-v0
  cql_weight: 1.0
  rollout_length: 5
  callback: *diagnostics
pen-cloned-v0:
  <<: *pen
  dataset: pen-cloned-v0
pen-expert-v0:
  <<: *pen
  dataset: pen-expert-v0

halfcheetah-random-v0: &locomotion
  n_timesteps: 1000000
  policy: MlpPolicy
  dataset: halfcheetah-random-v0
  cql_weight: 1.0
  rollout_length: 5
  callback: *diagnostics
halfcheetah-medium-v0:
  <<: *locomotion
  dataset: halfcheetah-medium-v0
  cql_weight: 0.5
halfcheetah-medium-replay-v0:
  <<: *locomotion
  dataset: halfcheetah-medium-replay-v0
  cql_weight: 0.5
halfcheetah-medium-expert-v0:
  <<: *locomotion
  dataset: halfcheetah-medium-expert-v0
  cql_weight: 5.0

hopper-random-v0:
  <<: *locomotion
  dataset: hopper-random-v0
  cql_weight: 1.0
hopper-medium-v0:
  <<: *locomotion
  dataset: hopper-medium-v0
  cql_weight: 5.0
hopper-medium-replay-v0:
  <<: *locomotion
  dataset: hopper-medium-replay-v0
  cql_weight: 0.5
hopper-medium-expert-v0:
  <<: *locomotion
  dataset: hopper-medium-expert-v0
  cql_weight: 5.0

walker2d-random-v0:
  <<: *locomotion
  dataset: walker2d-random-v0
  cql_weight: 1.0
  rollout_length: 1
walker2d-medium-v0:
  <<: *locomotion
  dataset: walker2d-medium-v0
  cql_weight: 5.0
  rollout_length: 1
walker2d-medium-replay-v0:
  <<: *locomotion
  dataset: walker2d-medium-replay-v0
  cql_weight: 0.5
  rollout_length: 1
walker2d-medium-expert-v0:
  <<: *locomotion
  dataset: walker2d-medium-expert-v0
  cql_weight: 5.0
  rollout_length: 1
