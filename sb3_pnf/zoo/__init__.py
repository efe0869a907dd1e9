"""
rl-baselines3-zoo integration: our algorithms, task envs, hyperparameter samplers and the offline experiment manager.

``python train.py ...`` is the zoo's own :func:`rl_zoo3.train.train` (its parser, its flow, its log layout
``logs/ALGO/ENV_N/``). This package plugs into it the documented way:

* :func:`register` adds ``combo`` / ``combo_pnf`` to ``rl_zoo3.ALGOS`` (the dict that ``train``, ``enjoy``,
  ``record_video`` and the experiment manager all read), their samplers (:mod:`sb3_pnf.zoo.samplers`) to
  ``HYPERPARAMS_SAMPLER`` and converters to ``HYPERPARAMS_CONVERTER``, and registers every task name
  (``pointmaze-umaze-v0``, ``pen-human-v0``, ``hopper-medium-replay-v0``, ...) as a gymnasium id. Importing this
  package registers them, so ``--gym-packages sb3_pnf.zoo`` works with the zoo's own scripts too.
* :class:`~sb3_pnf.zoo.manager.OfflineExperimentManager` is the zoo's ``ExperimentManager`` for offline training;
  :mod:`sb3_pnf.zoo.hyperparams` checks the hyperparameters, :mod:`sb3_pnf.zoo.storage` the Optuna storage.
* :mod:`sb3_pnf.zoo.cli`: :func:`~sb3_pnf.zoo.cli.train` runs ``rl_zoo3.train.train()`` with that manager
  (``python -m sb3_pnf.zoo train ...`` or ``train.py``); :func:`~sb3_pnf.zoo.cli.main` also dispatches ``enjoy``
  and ``record_video`` to the zoo's scripts.
"""

from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER
from rl_zoo3.utils import ALGOS

from sb3_pnf.envs.factory import register_task_envs
from sb3_pnf.zoo.hyperparams import ALGORITHMS
from sb3_pnf.zoo.manager import OfflineExperimentManager
from sb3_pnf.zoo.samplers import CONVERTERS, SAMPLERS


def register(envs: bool = True) -> None:
    """
    Register ``combo`` and ``combo_pnf`` with rl-baselines3-zoo (``ALGOS``, samplers, converters).

    Idempotent. ``rl_zoo3.ALGOS`` is the one dict that ``rl_zoo3.train``, ``enjoy``, ``record_video`` and the
    experiment manager import, so every zoo entry point sees the algorithms.

    :param envs: also register the task names as gymnasium ids (``register_task_envs`` of :mod:`sb3_pnf.envs`)
    """
    ALGOS.update(ALGORITHMS)
    HYPERPARAMS_SAMPLER.update(SAMPLERS)
    HYPERPARAMS_CONVERTER.update(CONVERTERS)
    if envs:
        register_task_envs()


# Importing the package registers the algorithms and the task ids (``--gym-packages sb3_pnf.zoo``).
register()

__all__ = ["ALGORITHMS", "OfflineExperimentManager", "register"]
