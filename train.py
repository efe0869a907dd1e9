"""Train with rl-baselines3-zoo's own ``train()``, with ``combo`` / ``combo_pnf`` and the task envs registered.

    python train.py                                              # quick start: PointMaze UMaze end to end
    python train.py --algo combo_pnf --env hopper-medium-replay-v0 --eval-freq 10000 --eval-episodes 10
    python train.py --algo combo --env pointmaze-large-v0 -n 200000 --seed 1 -f logs
    python train.py --algo combo_pnf --env walker2d-medium-replay-v0 -optimize --n-trials 20 --objective offline

Every zoo option works as in the zoo (``-n``, ``--eval-freq``, ``-params``, ``-conf``, ``-optimize``, ``--storage``,
...); see docs/training.md and :mod:`sb3_pnf.zoo.cli`.
"""

from sb3_pnf.zoo.cli import cli

if __name__ == "__main__":
    cli()
