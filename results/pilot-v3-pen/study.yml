# The convergence pilot's second pen run: COMBO at CQL weight 5.0 on pen-expert, because at the study's 0.5 the
# pilot's critic over-estimated (results/pilot-v3: average dataset Q 12 885 at 70 000 steps, above the admissible
# 6 772 from 30 000 steps on). 5.0 is the higher of OfflineRL-Kit's per-task COMBO weights (DESIGN: 0.5 or 5.0).
# Same seed, data and dynamics settings as results/pilot-v3, so its dataset copy and dynamics fit are the same job
# (same keys); they were copied from that folder instead of being made again.
#   python -m sb3_pnf.study run studies/pilot-v3-pen.yml --out results/pilot-v3-pen      (re-run to continue)
#   python -m sb3_pnf.study convergence results/pilot-v3-pen --cap 100000
name: pilot-v3-pen
description: >
  Convergence pilot for the CPU study v3, pen-expert at CQL weight 5.0: COMBO, seed 300, up to 500 000 gradient steps,
  evaluated every 10 000 steps on 20 episodes.
tasks:
  pen-expert-v0:
    dataset_expert: $SB3_PNF_EXPERTS/pen-v0.pickle
    dataset_expert_sha256: 061dba4907a76b83139ae5a8d0809faa9774dd028d12ce869036b620bd728740
variants:
  COMBO: {}
seeds: [300]
# The CPU study's settings (studies/cpu.yml) but the CQL weight.
hyperparams:
  policy_kwargs: {net_arch: [128, 128]}
  batch_size: 128
  learning_rate: 0.001
  actor_learning_rate: 0.0003
  cql_weight: 5.0
  cql_n_actions: 4
  rollout_batch_size: 5000
  dynamics_kwargs: {hidden_sizes: [200, 200, 200], weight_decays: [2.5e-5, 5.0e-5, 7.5e-5, 1.0e-4]}
  dynamics_max_epochs: 30
budget:
  n_timesteps: 500000
  eval_freq: 10000
  eval_episodes: 20
  checkpoint_freq: 10000
resources:
  cpus_per_run: 1
  gpus_per_run: 0
  device: cpu
