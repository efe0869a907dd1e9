# The paper's protocol ("Exploiting Generalization in Offline RL via Unseen State Augmentations"), as one file:
#   * tuning, per domain, selected offline and transferred, as the paper did: the mazes on Maze2D-Medium, the pen
#     datasets on Pen-Human, MuJoCo on walker2d-medium-replay; over its grid (delta_max 1e-5 ... 0.5, n_steps
#     1 / 2 / 4 / 8, f_aug 0.5 / 0.9 / 1.0 for PnF-Qgrad; delta_max x f_aug with one step for PnF-Rand), 2 seeds
#     (the paper does not say how many) that no evaluation run uses (100, 101: a choice is never judged on the runs
#     it was made on), the offline rule of sb3_pnf/study/selection.py;
#   * Maze2D / Pen figure: COMBO, PnF-Qgrad and PnF-Rand on the three mazes and the three pen datasets;
#   * Table 1: COMBO and PnF-Qgrad on the twelve MuJoCo locomotion datasets;
#   * sign ablation: PnF +ve only / -ve only on pen-human (the chosen PnF-Qgrad settings, as the paper inherits them);
#   * 6 seeds; 1 M gradient steps per run (1000 epochs x 1000 steps, as the COMBO code it builds on).
# Other hyperparameters are those of zoo_configs/combo.yml / combo_pnf.yml for each task.
# Meant for a cluster or a GPU:  python -m sb3_pnf.study run studies/paper.yml --address auto --out results/paper
# Its size here:                 python -m sb3_pnf.study run studies/paper.yml --dry-run
name: paper
description: >
  The paper's experiments: the Maze2D / Pen comparison of COMBO, PnF-Qgrad and PnF-Rand, Table 1 (COMBO vs
  PnF-Qgrad on D4RL locomotion) and the sign ablation on pen-human, 6 seeds, 1 M gradient steps per run.
tasks:
  - pointmaze-umaze-v0
  - pointmaze-medium-v0
  - pointmaze-large-v0
  - pen-human-v0
  - pen-cloned-v0
  - pen-expert-v0
  - halfcheetah-random-v0
  - hopper-random-v0
  - walker2d-random-v0
  - halfcheetah-medium-v0
  - hopper-medium-v0
  - walker2d-medium-v0
  - halfcheetah-medium-replay-v0
  - hopper-medium-replay-v0
  - walker2d-medium-replay-v0
  - halfcheetah-medium-expert-v0
  - hopper-medium-expert-v0
  - walker2d-medium-expert-v0
tuning:
  maze:
    tasks: [pointmaze-medium-v0]
    transfer_to: [pointmaze-umaze-v0, pointmaze-medium-v0, pointmaze-large-v0]
    seeds: [100, 101]
    variants:
      PnF-Qgrad: {grid: {delta_max: [1.0e-5, 5.0e-5, 1.0e-4, 5.0e-4, 0.001, 0.005, 0.01, 0.05, 0.1, 0.5], n_steps: [1, 2, 4, 8], f_aug: [0.5, 0.9, 1.0]}}
      PnF-Rand: {grid: {delta_max: [1.0e-5, 5.0e-5, 1.0e-4, 5.0e-4, 0.001, 0.005, 0.01, 0.05, 0.1, 0.5], f_aug: [0.5, 0.9, 1.0]}}
  pen:
    tasks: [pen-human-v0]
    transfer_to: [pen-human-v0, pen-cloned-v0, pen-expert-v0]
    seeds: [100, 101]
    variants:
      PnF-Qgrad: {grid: {delta_max: [1.0e-5, 5.0e-5, 1.0e-4, 5.0e-4, 0.001, 0.005, 0.01, 0.05, 0.1, 0.5], n_steps: [1, 2, 4, 8], f_aug: [0.5, 0.9, 1.0]}}
      PnF-Rand: {grid: {delta_max: [1.0e-5, 5.0e-5, 1.0e-4, 5.0e-4, 0.001, 0.005, 0.01, 0.05, 0.1, 0.5], f_aug: [0.5, 0.9, 1.0]}}
  mujoco:
    tasks: [walker2d-medium-replay-v0]
    transfer_to:
      - halfcheetah-random-v0
      - hopper-random-v0
      - walker2d-random-v0
      - halfcheetah-medium-v0
      - hopper-medium-v0
      - walker2d-medium-v0
      - halfcheetah-medium-replay-v0
      - hopper-medium-replay-v0
      - walker2d-medium-replay-v0
      - halfcheetah-medium-expert-v0
      - hopper-medium-expert-v0
      - walker2d-medium-expert-v0
    seeds: [100, 101]
    variants:
      PnF-Qgrad: {grid: {delta_max: [1.0e-5, 5.0e-5, 1.0e-4, 5.0e-4, 0.001, 0.005, 0.01, 0.05, 0.1, 0.5], n_steps: [1, 2, 4, 8], f_aug: [0.5, 0.9, 1.0]}}
variants:
  COMBO: {}
  PnF-Qgrad: {selected: PnF-Qgrad}
  PnF-Rand:
    selected: PnF-Rand
    tasks: [pointmaze-umaze-v0, pointmaze-medium-v0, pointmaze-large-v0, pen-human-v0, pen-cloned-v0, pen-expert-v0]
  PnF +ve only: {selected: PnF-Qgrad, tasks: [pen-human-v0]}
  PnF -ve only: {selected: PnF-Qgrad, tasks: [pen-human-v0]}
seeds: 6
budget:
  n_timesteps: 1000000
  eval_freq: 10000
  eval_episodes: 10
  checkpoint_freq: 50000
resources:
  cpus_per_run: 4
  gpus_per_run: 0.25
  device: auto
