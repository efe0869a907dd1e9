# The CPU study, v3: the paper's Table 1 protocol at a scale where the algorithms learn, on D4RL-level data.
#   python -m sb3_pnf.study run studies/pilot-v3.yml --out results/pilot-v3   (first: the convergence pilot)
#   python -m sb3_pnf.study convergence results/pilot-v3 --cap 100000         (its verdict per task at the cap)
#   python -m sb3_pnf.study run studies/cpu.yml --dry-run                     (the whole study's wall time)
#   python -m sb3_pnf.study run studies/cpu.yml --out results/cpu-v3          (re-run the same command to continue)
#   python -m sb3_pnf.study report results/cpu-v3 --pilot results/pilot-v3 --filter-response
# Stage 1 (tuning), as the paper's Table 1: PnF tuned once, on walker2d medium-replay, over delta_max {0.01, 0.1, 0.5}
# x n_steps {1, 4} for PnF-Qgrad and delta_max {0.1, 0.5} for PnF-Rand, on tuning seeds 100 and 101 that no
# evaluation run uses, chosen by the offline rule (lowest admissible average dataset Q-value: this project's reading
# of COMBO's and Kumar et al.'s guidance, sb3_pnf/study/selection.py), the online oracle reported beside it.
# Stage 2 (evaluation): COMBO and the chosen PnF-Qgrad / PnF-Rand, transferred to every task, 5 fresh seeds, on
# walker2d medium-replay (a SAC stopped at D4RL's medium level, its replay buffer), pen-expert (the DAPG policy,
# 5 000 episodes) and PointMaze UMaze (D4RL's 1 M steps); the controls Filter only and Perturb only on walker2d and
# UMaze.
# The budget (results/pilot-v3/CONVERGENCE.md, `convergence results/pilot-v3 --cap 100000`): 100 000 gradient steps,
# the smallest budget the rule can judge with evaluations every 10 000 steps (3 in its last 20 %) and about what this
# machine affords in a day. There walker2d's dataset Q is flat and its score is not, pen's dataset Q still falls: each
# task enters only the claims whose pilot curve settled (`report --pilot results/pilot-v3`). The dry run prices the
# study at about 22 h on a busy machine; the pilot's runs went slower (results/cpu-v3/NOTES.md, check-estimate).
# pen-expert keeps CQL weight 0.5: at 5.0 its dataset Q rose faster still (results/pilot-v3-pen).
# The pen's expert file is named through SB3_PNF_EXPERTS, the folder holding hand_dapg's pen-v0.pickle.
# v2 (40 000 steps, reduced datasets, evaluation seeds shared with tuning) stays readable in results/cpu-v2 with its
# study file (results/cpu-v2/study.yml); v1 in results/cpu.
name: cpu-v3
description: >
  CPU protocol v3 (the paper's Table 1): PnF tuned once on walker2d medium-replay (seeds 100, 101) and transferred;
  COMBO, PnF-Qgrad and PnF-Rand on walker2d medium-replay, pen-expert and PointMaze UMaze with D4RL-level data, the
  Filter only / Perturb only controls on walker2d and UMaze, 5 evaluation seeds.
tasks:
  walker2d-medium-replay-v0: {}
  pen-expert-v0:
    dataset_expert: $SB3_PNF_EXPERTS/pen-v0.pickle
    dataset_expert_sha256: 061dba4907a76b83139ae5a8d0809faa9774dd028d12ce869036b620bd728740
  pointmaze-umaze-v0: {}
tuning:
  table1:
    tasks: [walker2d-medium-replay-v0]
    transfer_to: [walker2d-medium-replay-v0, pen-expert-v0, pointmaze-umaze-v0]
    seeds: [100, 101]
    select: offline
    variants:
      PnF-Qgrad: {grid: {delta_max: [0.01, 0.1, 0.5], n_steps: [1, 4]}}
      PnF-Rand: {grid: {delta_max: [0.1, 0.5]}}
variants:
  COMBO: {}
  PnF-Qgrad: {selected: PnF-Qgrad}
  PnF-Rand: {selected: PnF-Rand}
  Filter only: {tasks: [walker2d-medium-replay-v0, pointmaze-umaze-v0]}
  Perturb only: {selected: PnF-Qgrad, tasks: [walker2d-medium-replay-v0, pointmaze-umaze-v0]}
seeds: [0, 1, 2, 3, 4]
# The v2 study's settings (the quick start's networks, a 3 x 200 dynamics ensemble for walker2d's 17-dimensional state).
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
  n_timesteps: 100000
  eval_freq: 10000
  eval_episodes: 20
  checkpoint_freq: 10000
  max_wall_hours: 24
resources:
  cpus_per_run: 1
  gpus_per_run: 0
  device: cpu
