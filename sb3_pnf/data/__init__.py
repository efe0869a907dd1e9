"""Offline datasets: loading (Minari, D4RL HDF5, npz, arrays, SB3 replay buffers), validation, local generation.

* :mod:`.loaders` — the on-disk formats; :mod:`.dataset` — :class:`OfflineDataset`;
* :mod:`.store` — dataset ids, finding and generating a task's dataset (:func:`ensure_dataset`);
* :mod:`.collectors` — the D4RL recipes, one module each; :mod:`.validation` — does a dataset belong to an env.
"""

from sb3_pnf.data.dataset import OfflineDataset, TransitionBatch, make_offline_dataset, read_dataset_arrays
from sb3_pnf.data.loaders import load_hdf5, load_minari, load_npz, save_hdf5
from sb3_pnf.data.store import DatasetNotAvailableError, ensure_dataset, resolve_dataset, resolve_dataset_id
from sb3_pnf.data.validation import DatasetMismatchError, validate_against_env, validate_minari_dataset

__all__ = [
    "DatasetMismatchError",
    "DatasetNotAvailableError",
    "OfflineDataset",
    "TransitionBatch",
    "ensure_dataset",
    "load_hdf5",
    "load_minari",
    "load_npz",
    "make_offline_dataset",
    "read_dataset_arrays",
    "resolve_dataset",
    "resolve_dataset_id",
    "save_hdf5",
    "validate_against_env",
    "validate_minari_dataset",
]
