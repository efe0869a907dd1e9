"""A run's TensorBoard scalars, read back from the event files SB3's logger wrote (``LOG_FOLDER/tb/**``).

The events hold what a run logged at every rollout (PnF's statistics, the rollout's time) and are not committed: what
is read from them is summarised beside the run where it must outlive the events.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def event_files(log_folder: Path) -> list[Path]:
    """The run's event files in the order they were written (a resumed run writes one per launch)."""
    # the file name starts with the launch's Unix time (same number of digits for centuries): name order is time order
    return sorted(Path(log_folder).glob("tb/**/events.out.tfevents.*"), key=lambda path: path.name)


def _scalar_events(log_folder: Path, tags: Sequence[str]) -> Iterator[tuple[str, Any]]:
    """``(tag, event)`` for every value logged under one of ``tags``, over the run's event files in order."""
    for path in event_files(log_folder):
        accumulator = EventAccumulator(str(path), size_guidance={"scalars": 0})  # 0: keep every value
        accumulator.Reload()
        logged = set(accumulator.Tags().get("scalars", []))
        for tag in tags:
            if tag in logged:
                yield from ((tag, event) for event in accumulator.Scalars(tag))


def scalar_records(log_folder: Path, tags: Sequence[str]) -> dict[str, dict[int, float]]:
    """
    Each of ``tags`` as step -> value, over the run's event files in order: where a resumed run logged a step again
    (it replays from its checkpoint), the later value stands, so a step counts once. A tag never logged: empty.

    :param log_folder: the zoo's ``--log-folder`` of the run, holding ``tb/``
    """
    records: dict[str, dict[int, float]] = {tag: {} for tag in tags}
    for tag, event in _scalar_events(log_folder, tags):
        records[tag][int(event.step)] = float(event.value)
    return {tag: dict(sorted(values.items())) for tag, values in records.items()}


def scalar_series(log_folder: Path, tags: Sequence[str]) -> dict[str, list[float]]:
    """
    Every value logged under each of ``tags``, over the run's event files in order (a tag the run never logged:
    an empty list).

    :param log_folder: the zoo's ``--log-folder`` of the run, holding ``tb/``
    """
    series: dict[str, list[float]] = {tag: [] for tag in tags}
    for tag, event in _scalar_events(log_folder, tags):
        series[tag].append(event.value)
    return series


__all__ = ["event_files", "scalar_records", "scalar_series"]
