"""Offline datasets: loading (Minari, D4RL HDF5, npz, arrays, SB3 replay buffers), validation, local generation."""

from sb3_pnf.data.dataset import OfflineDataset, TransitionBatch, make_offline_dataset, read_dataset_arrays
from sb3_pnf.data.loaders import load_hdf5, load_minari, load_npz, save_hdf5

__all__ = [
    "OfflineDataset",
    "TransitionBatch",
    "load_hdf5",
    "load_minari",
    "load_npz",
    "make_offline_dataset",
    "read_dataset_arrays",
    "save_hdf5",
]
