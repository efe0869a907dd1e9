# The paper's protocol ("Exploiting Generalization in Offline RL via Unseen State Augmentations"):
#   * Maze2D / Pen figure: COMBO, PnF-Qgrad and PnF-Rand on the three mazes and the three pen datasets;
#   * Table 1: COMBO and PnF-Qgrad on the twelve MuJoCo locomotion datasets;
#   * sign ablation: PnF +ve only / -ve only on pen-human (hyperparameters inherited from PnF-Qgrad);
#   * 6 seeds; 1 M gradient steps per run (1000 epochs x 1000 steps, as the COMBO code it builds on);
#   * PnF-Qgrad delta_max 0.001, n_steps 4; PnF-Rand delta_max 0.1, n_steps 1 (the values the paper reports);
#     f_aug 0.5 (the smallest of its grid, which guarantees half of the start states are augmented).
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
variants:
  COMBO:
    algo: combo
  PnF-Qgrad:
    algo: combo_pnf
    hyperparams: {f_aug: 0.5, n_steps: 4, delta_max: 0.001}
  PnF-Rand:
    algo: combo_pnf
    hyperparams: {perturbation: random, f_aug: 0.5, n_steps: 1, delta_max: 0.1}
    tasks: [pointmaze-umaze-v0, pointmaze-medium-v0, pointmaze-large-v0, pen-human-v0, pen-cloned-v0, pen-expert-v0]
  PnF +ve only:
    algo: combo_pnf
    hyperparams: {sign: positive, f_aug: 0.5, n_steps: 4, delta_max: 0.001}
    tasks: [pen-human-v0]
  PnF -ve only:
    algo: combo_pnf
    hyperparams: {sign: negative, f_aug: 0.5, n_steps: 4, delta_max: 0.001}
    tasks: [pen-human-v0]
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
