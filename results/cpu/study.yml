# A reduced protocol of the paper's study whose runs fit on a 2-core CPU machine in about 6 hours (dataset
# generation apart), resumable across interruptions:
#   python -m sb3_pnf.study run studies/cpu.yml --out results/cpu      (re-run the same command to continue)
#   python -m sb3_pnf.study report results/cpu
# Reduced against studies/paper.yml: 3 tasks, 3 seeds, smaller networks and rollout batches, fewer gradient steps,
# smaller generated datasets (maze: 200 000 / 400 000 steps instead of D4RL's 1 M / 4 M; walker2d medium-replay
# from a 200 000-step SAC run instead of 1 M). The PnF hyperparameters are the paper's (PnF-Qgrad delta_max 0.001,
# n_steps 4; PnF-Rand delta_max 0.1, n_steps 1; f_aug 0.5); the sign ablations inherit PnF-Qgrad's, on umaze.
# The step budget comes from the measured speed (docs/study.md, `--dry-run`).
name: cpu
description: >
  Reduced CPU protocol: COMBO, PnF-Qgrad and PnF-Rand on PointMaze UMaze / Large and Walker2d medium-replay, and
  the sign ablations on UMaze, 3 seeds, 60 000 gradient steps per run, the quick start's small networks.
tasks:
  pointmaze-umaze-v0: {dataset_steps: 200000}
  pointmaze-large-v0: {dataset_steps: 400000}
  walker2d-medium-replay-v0: {dataset_sac_steps: 200000}
variants:
  COMBO: {}
  PnF-Qgrad: {hyperparams: {f_aug: 0.5}}
  PnF-Rand: {hyperparams: {f_aug: 0.5}}
  PnF +ve only:
    hyperparams: {f_aug: 0.5}
    tasks: [pointmaze-umaze-v0]
  PnF -ve only:
    hyperparams: {f_aug: 0.5}
    tasks: [pointmaze-umaze-v0]
seeds: [0, 1, 2]
# The quick start's settings (zoo_configs/quickstart.yml: 54.5 on umaze after 60 000 steps), with larger dynamics
# networks for walker2d's 17-dimensional state.
hyperparams:
  policy_kwargs: {net_arch: [128, 128]}
  batch_size: 128
  learning_rate: 0.001
  actor_learning_rate: 0.0003
  cql_weight: 0.5
  cql_n_actions: 4
  rollout_batch_size: 5000
  dynamics_kwargs: {hidden_sizes: [200, 200, 200], weight_decays: [2.5e-5, 5.0e-5, 7.5e-5, 1.0e-4]}
  dynamics_max_epochs: 50
budget:
  n_timesteps: 60000
  eval_freq: 10000
  eval_episodes: 10
  checkpoint_freq: 5000
resources:
  cpus_per_run: 1
  gpus_per_run: 0
  device: cpu
