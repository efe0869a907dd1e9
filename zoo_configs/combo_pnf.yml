# COMBO + Perturb-and-Filter (the paper's COMBO PnF-Qgrad) on the tasks of the paper, in rl-baselines3-zoo's format:
#   python train.py --algo combo_pnf --env walker2d-medium-replay-v0
#
# Same COMBO settings and datasets as combo.yml, plus the PnF knobs:
#   f_aug (fraction of rollout start states replaced by PnF states; paper grid 0.5 / 0.9 / 1.0),
#   n_steps (Q-gradient steps; 1 / 2 / 4 / 8), delta_max (max step size; 1e-5 ... 0.5, log grid).
# The paper reports its tuned values for pen-human only (delta_max 0.001, n_steps 4); they are the starting point
# everywhere here. Tune them per task with the sampler:
#   python train.py --algo combo_pnf --env TASK -optimize --search-space pnf --objective offline
# Ablations are hyperparameters (quote strings: the zoo evaluates -params values as Python):
#   PnF-Rand:       -params perturbation:"'random'" delta_max:0.1
#   sign ablations: -params sign:"'positive'"   or   sign:"'negative'"

pointmaze-umaze-v0: &maze
  f_aug: 0.5
  n_steps: 4
  delta_max: 0.001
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
  f_aug: 0.5
  n_steps: 4
  delta_max: 0.001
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
  f_aug: 0.5
  n_steps: 4
  delta_max: 0.001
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
