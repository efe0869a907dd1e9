"""Shared fixtures: no network, tiny configurations, small datasets collected from real envs."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch as th

from sb3_pnf.data.collectors.episodes import collect_transitions

# Under pytest-xdist (`pytest -n auto`) every worker is a process with torch's default of one thread per core: share
# the cores instead, so two workers on two cores do not each run two threads.
if os.environ.get("PYTEST_XDIST_WORKER_COUNT"):
    th.set_num_threads(max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))

# The studies' start-up storage check gives each Ray node 60 s to answer; with every core busy (the suite's workers
# beside other work) Ray can take longer than that to start the check's worker process. Patience, not a wrong answer:
# a node that cannot use the storage still answers at once with its error.
os.environ.setdefault("SB3_PNF_NODE_CHECK_TIMEOUT_S", "300")



@pytest.fixture(autouse=True, scope="session")
def _local_folders(tmp_path_factory: pytest.TempPathFactory):
    """
    Folders the code reads and writes by environment variable, pointed into the session's temporary folder: Minari's
    datasets (never ~/.minari, never a hub), the study jobs' node scratch (their dataset and dynamics caches would
    stay in the system's temporary folder after every run of the suite) and SB3's logger folder (each ``learn``
    without a log folder makes an empty ``SB3-<time>`` folder there). Restored afterwards.
    """
    folders = {"MINARI_DATASETS_PATH": "minari_datasets", "SB3_PNF_SCRATCH": "study_scratch", "SB3_LOGDIR": "sb3_logs"}
    old = {name: os.environ.get(name) for name in folders}
    for name, folder in folders.items():
        os.environ[name] = str(tmp_path_factory.mktemp(folder))
    yield
    for name, value in old.items():
        if value is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = value


def collect_random_transitions(env_id: str, n_steps: int, seed: int = 0) -> dict[str, np.ndarray]:
    """D4RL-layout arrays from a uniform-random policy on a real env (next_obs from the same episode)."""
    return collect_transitions(env_id, n_steps, seed=seed)


# Small networks so a test run takes seconds; the algorithm's code path is the same as at full size.
TINY_KWARGS = dict(
    batch_size=64,
    rollout_batch_size=500,
    rollout_freq=50,
    rollout_length=2,
    dynamics_kwargs=dict(hidden_sizes=(32, 32), weight_decays=(0.0, 0.0, 0.0), n_members=3, n_elites=2),
    dynamics_max_epochs=2,
    policy_kwargs=dict(net_arch=[32, 32]),
)


@pytest.fixture(scope="session")
def pendulum_data() -> dict[str, np.ndarray]:
    return collect_random_transitions("Pendulum-v1", 2000)


# The same tiny configuration as zoo `-params` (train.py and the analysis tests; each adds its rollout_batch_size).
TINY_ZOO_PARAMS = [
    "dataset_steps:2000",
    "policy_kwargs:dict(net_arch=[32, 32])",
    "dynamics_kwargs:dict(hidden_sizes=(32, 32), weight_decays=(0, 0, 0), n_members=3, n_elites=2)",
    "batch_size:64",
    "cql_n_actions:2",
    "dynamics_max_epochs:2",
    "callback:['sb3_pnf.training.callbacks.DatasetQCallback',"
    " {'sb3_pnf.training.callbacks.DynamicsDiagnosticsCallback': {'n_states': 100}}]",
]


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny networks: one torch thread is as fast as two and immune to a busy machine. Restored afterwards."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)
