"""The global random number generator states of python, numpy and torch, to store in a checkpoint and restore."""

from __future__ import annotations

import random
import warnings
from typing import Any

import numpy as np
import torch as th


def get_rng_states() -> dict[str, Any]:
    """The global RNG states of python, numpy (legacy global generator) and torch (CPU, and CUDA when initialised)."""
    name, keys, pos, has_gauss, cached_gaussian = np.random.get_state()
    cuda = th.cuda.get_rng_state_all() if th.cuda.is_available() and th.cuda.is_initialized() else []
    return {
        "python": random.getstate(),
        "numpy": {
            "name": str(name),
            "keys": th.from_numpy(np.asarray(keys, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached_gaussian),
        },
        "torch": th.get_rng_state(),
        "cuda": list(cuda),
    }


def set_rng_states(states: dict[str, Any]) -> None:
    """Restore states returned by :func:`get_rng_states` (CUDA states only when the device count matches)."""
    version, internal, gauss = states["python"]
    random.setstate((version, tuple(internal), gauss))
    np_state = states["numpy"]
    np.random.set_state(
        (
            np_state["name"],
            np_state["keys"].numpy().astype(np.uint32),
            np_state["pos"],
            np_state["has_gauss"],
            np_state["cached_gaussian"],
        )
    )
    th.set_rng_state(states["torch"])
    cuda = states.get("cuda") or []
    if cuda and th.cuda.is_available():
        if len(cuda) == th.cuda.device_count():
            th.cuda.set_rng_state_all(cuda)
        else:
            warnings.warn(
                f"The checkpoint holds {len(cuda)} CUDA RNG states but {th.cuda.device_count()} devices are visible: "
                "CUDA RNG states not restored, the resumed run will not repeat the original one exactly."
            )
