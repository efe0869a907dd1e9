# The CPU study, v2: the paper's protocol (tune per domain offline, transfer, evaluate), reduced to fit this
# 2-core machine in about 10-12 hours, with two controls the paper does not have. Resumable across interruptions:
#   python -m sb3_pnf.study run studies/cpu.yml --out results/cpu-v2     (re-run the same command to continue)
#   python -m sb3_pnf.study report results/cpu-v2
# Stage 1 (tuning) as the paper did, per domain: the mazes on one maze (the paper's Maze2D-Medium) and MuJoCo on
# walker2d-medium-replay, over delta_max x n_steps for PnF-Qgrad and delta_max for PnF-Rand, 2 seeds, chosen by the
# offline rule (lowest admissible average dataset Q-value; sb3_pnf/study/selection.py), the online oracle reported.
# Stage 2 (evaluation): COMBO and the chosen PnF-Qgrad / PnF-Rand on PointMaze UMaze and Large and on walker2d
# medium-replay, 5 seeds; the controls Filter only (the filter re-selects seen states, nothing moves) and Perturb
# only (PnF-Qgrad's chosen moves, no filter) on both mazes; the sign ablations (the chosen PnF-Qgrad settings) and
# COMBO with rho_s="model" (the CQL push-down on model states only, the former default) on UMaze.
# Reduced against studies/paper.yml: smaller generated datasets (maze 200 000 / 300 000 / 400 000 steps instead of
# D4RL's 1 M / 2 M / 4 M; walker2d medium-replay from a 200 000-step SAC run instead of 1 M), the quick start's
# networks, fewer gradient steps; the budget comes from the measured speed (docs/study.md, `--dry-run`).
# The first CPU study (v1: the paper's Pen-Human settings untuned, 8 of 33 runs) stays readable in results/cpu
# (its study file is results/cpu/study.yml).
name: cpu-v2
description: >
  CPU protocol v2: PnF tuned per domain offline (mazes on PointMaze Medium, MuJoCo on walker2d medium-replay, 2 seeds)
  and transferred; COMBO, PnF-Qgrad and PnF-Rand on PointMaze UMaze / Large and walker2d medium-replay, the Filter
  only / Perturb only controls on the mazes, the sign ablations and rho_s="model" on UMaze, 5 seeds.
tasks:
  pointmaze-medium-v0: {dataset_steps: 300000}
  pointmaze-umaze-v0: {dataset_steps: 200000}
  pointmaze-large-v0: {dataset_steps: 400000}
  walker2d-medium-replay-v0: {dataset_sac_steps: 200000}
tuning:
  maze:
    tasks: [pointmaze-medium-v0]
    transfer_to: [pointmaze-umaze-v0, pointmaze-large-v0]
    seeds: [0, 1]
    select: offline
    variants:
      PnF-Qgrad: {grid: {delta_max: [0.001, 0.01, 0.1, 0.5], n_steps: [1, 4]}}
      PnF-Rand: {grid: {delta_max: [0.1, 0.5]}}
  mujoco:
    tasks: [walker2d-medium-replay-v0]
    transfer_to: [walker2d-medium-replay-v0]
    seeds: [0, 1]
    select: offline
    variants:
      PnF-Qgrad: {grid: {delta_max: [0.001, 0.01, 0.1, 0.5], n_steps: [1, 4]}}
      PnF-Rand: {grid: {delta_max: [0.1, 0.5]}}
variants:
  COMBO: {}
  PnF-Qgrad: {selected: PnF-Qgrad}
  PnF-Rand: {selected: PnF-Rand}
  Filter only: {tasks: [pointmaze-umaze-v0, pointmaze-large-v0]}
  Perturb only: {selected: PnF-Qgrad, tasks: [pointmaze-umaze-v0, pointmaze-large-v0]}
  PnF +ve only: {selected: PnF-Qgrad, tasks: [pointmaze-umaze-v0]}
  PnF -ve only: {selected: PnF-Qgrad, tasks: [pointmaze-umaze-v0]}
  COMBO rho_s model:
    algo: combo
    hyperparams: {rho_s: model}
    tasks: [pointmaze-umaze-v0]
seeds: [0, 1, 2, 3, 4]
# The quick start's settings (zoo_configs/quickstart.yml), with larger dynamics networks for walker2d's
# 17-dimensional state (the same for every task, so the mazes' rollouts cost what walker2d's do).
hyperparams:
  policy_kwargs: {net_arch: [128, 128]}
  batch_size: 128
  learning_rate: 0.001
  actor_learning_rate: 0.0003
  cql_weight: 0.5
  cql_n_actions: 4
  rollout_batch_size: 5000
  dynamics_kwargs: {hidden_sizes: [200, 200, 200], weight_decays: [2.5e-5, 5.0e-5, 7.5e-5, 1.0e-4]}
  dynamics_max_epochs: 30
budget:
  n_timesteps: 40000
  eval_freq: 10000
  eval_episodes: 10
  checkpoint_freq: 5000
resources:
  cpus_per_run: 1
  gpus_per_run: 0
  device: cpu
