"""
The report's analyses of trained models: a finished run's model loaded with its stored dataset
(:func:`load_study_model`), the distances of the unseen states its rollouts visit (:func:`histogram_distances`,
:func:`nn_median_table`) and PnF's filter against the step size (:func:`best_filter_response`).

They need a run's trained model, which a study folder does not commit (nor its stored datasets): on another machine
only the runs finished there have one. So what they measure on a model is kept beside RESULTS.md (committed) and a
later report reuses it for the same run instead of needing the model again.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

# (the function under another name: write_report has a `filter_response` switch)
from sb3_pnf.analysis.filter_response import filter_response as measure_filter_response
from sb3_pnf.analysis.filter_response import response_json
from sb3_pnf.analysis.studies import load_run_model, unseen_state_distances
from sb3_pnf.common.io import atomic_path, write_text_atomic
from sb3_pnf.study.folder import StudyFolder
from sb3_pnf.study.job import JobFailed, stage_dataset
from sb3_pnf.study.report.collect import BASELINE, RunResult, evaluation_stage, finished_runs
from sb3_pnf.study.spec import RunSpec

#: Said where an analysis has nothing to show: no model is here and no earlier report recorded its result.
NO_MODEL = (
    "No finished run's model is on this machine and no earlier report recorded this for one (models are not committed "
    "with a study folder): a report made where the runs finished has it."
)
#: Rollout horizons of the nearest-neighbour histograms (the paper's Figure 6).
NN_HORIZONS = (1, 5, 10)
#: The variants the paper's Figure 6 compares with the baseline (the nearest-neighbour histograms).
NN_COMPARED = ("PnF-Qgrad", "PnF-Rand")


@contextlib.contextmanager
def _stored_dataset(folder: StudyFolder, spec: RunSpec) -> Iterator[str | None]:
    """
    While a run's model loads: the study's stored copy of its dataset, staged as a study job stages it (copied into
    this machine's scratch once, its fingerprint checked, generation forbidden). A report never makes data (for
    walker2d an hour of SAC, and perhaps other data than the runs were trained on), and never writes into the stored
    copy (loading a Minari dataset leaves a cache of its arrays beside it, which would change its fingerprint).

    :return: (yields) the file to load instead of the one ``config.yml`` names (a file dataset), else None
    :raises FileNotFoundError: the stored copy is not here, or is not the copy the run was trained on
    """
    key = folder.dataset_key(spec)
    record = folder.storage.read_json(f"{key}/record.json")
    used = (folder.read_state(spec).get("inputs") or {}).get("dataset")
    if not isinstance(record, dict) or (used and used != record.get("fingerprint")):
        raise FileNotFoundError(f"The stored copy of the dataset {spec.name} was trained on is not in "
                                f"{folder.storage.path(key)}.")  # fmt: skip
    try:
        env, dataset = stage_dataset({"kind": "report", "name": spec.name, "dataset_key": key}, folder.storage, record)
    except JobFailed as exc:
        raise FileNotFoundError(exc.cause) from None
    saved = {name: os.environ.get(name) for name in env}
    try:
        os.environ.update(env)
        yield dataset
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def load_study_model(folder: StudyFolder, result: RunResult) -> Any | None:
    """A finished run's trained model with its dataset, or None where either is not on this machine."""
    if result.run is None:
        return None
    try:
        result.run.model_path()
        with _stored_dataset(folder, result.spec) as dataset:
            return load_run_model(result.run, dataset=dataset)
    except FileNotFoundError:  # the model, or its stored dataset (also DatasetNotAvailableError), is not here
        return None


def _has_model(result: RunResult) -> bool:
    """Whether a finished run's final model is on this machine (not loaded: :func:`load_study_model` loads it)."""
    try:
        result.run.model_path()
    except FileNotFoundError:
        return False
    return True


def _finished_at(folder: StudyFolder, result: RunResult) -> float | None:
    """When the run finished: with its name, what says an analysis recorded for it is of this run's model."""
    return folder.read_state(result.spec).get("finished")


# ---------------------------------------------------------------------------------------------------- nearest neighbours
def nn_variants(frame: pd.DataFrame, baseline: str, main_arms: Sequence[str]) -> list[str]:
    """The histograms' variants: the baseline, the paper's PnF variants, and those rliable aggregates, where they ran."""
    present = set(evaluation_stage(frame)["variant"])
    return [v for v in dict.fromkeys([baseline, *NN_COMPARED, *main_arms]) if v in present]


def read_nn_distances(path: Path) -> tuple[dict[str, Any], dict[str, dict[int, np.ndarray]]]:
    """The distances an earlier report measured (``nn_distances_TASK.npz``): its settings and variant -> horizon -> values."""
    if not path.is_file():
        return {}, {}
    with np.load(path) as recorded:
        meta = json.loads(str(recorded["meta"]))
        return meta, {v: {h: recorded[f"{v}|h{h}"] for h in meta["horizons"]} for v in meta["runs"]}


def write_nn_distances(path: Path, meta: dict[str, Any], distances: dict[str, dict[int, np.ndarray]]) -> None:
    arrays = {f"{v}|h{h}": np.asarray(d, dtype=np.float32) for v, per_h in distances.items() for h, d in per_h.items()}
    with atomic_path(path, suffix=".npz") as tmp, open(tmp, "wb") as handle:
        np.savez_compressed(handle, meta=np.array(json.dumps(meta)), **arrays)


def histogram_distances(
    folder: StudyFolder,
    groups: Mapping[str, Sequence[RunResult]],
    variants: Sequence[str],
    record: Path,
    n_starts: int,
    task: str,
) -> tuple[dict[str, dict[int, np.ndarray]], dict[str, dict[str, Any]]]:
    """
    The distances of one task's histograms, one run per variant: the runs of one seed where a seed has every
    variant's distances recorded or its model here (the lowest such seed, so the variants differ in nothing else),
    else each variant's lowest finished seed whose distances an earlier report recorded (``record``,
    ``nn_distances_TASK.npz`` beside RESULTS.md) or whose model is on this machine (measured now, and the record
    written).

    :param groups: variant -> the task's finished results, lowest seed first (:func:`~.collect.finished_runs`)
    :param variants: the variants to show, in order
    :return: variant -> horizon -> distances, and variant -> the run shown (``run``: its name, ``finished``)
    """
    meta, recorded = read_nn_distances(record)
    # measured with other settings: not comparable with what is measured now, and kept as it is
    same_settings = meta.get("n_starts") == n_starts and meta.get("horizons") == list(NN_HORIZONS)
    entries = {v: e if isinstance(e, dict) else {"run": e} for v, e in meta.get("runs", {}).items()}

    def is_recorded(variant: str, result: RunResult) -> bool:
        earlier = entries.get(variant, {})
        same_run = earlier.get("run") == result.spec.name
        return same_settings and same_run and earlier.get("finished") in (None, _finished_at(folder, result))

    def available(variant: str, result: RunResult) -> bool:
        return is_recorded(variant, result) or (result.run is not None and _has_model(result))

    shown = [v for v in variants if groups.get(v)]
    seeds = [{r.spec.seed for r in groups[v] if available(v, r)} for v in shown]
    shared = min(set.intersection(*seeds), default=None) if seeds else None
    distances: dict[str, dict[int, np.ndarray]] = {}
    used: dict[str, dict[str, Any]] = {}
    for variant in variants:
        # the shared seed's run first (a stable sort: then the lowest seeds, as before)
        for result in sorted(groups.get(variant, []), key=lambda r: r.spec.seed != shared):
            entry = {"run": result.spec.name, "finished": _finished_at(folder, result)}
            if is_recorded(variant, result):
                distances[variant] = recorded[variant]
            elif (model := load_study_model(folder, result)) is not None:
                distances[variant] = unseen_state_distances(model, horizons=NN_HORIZONS, n_starts=n_starts, task=task)
            else:
                continue
            used[variant] = entry
            break
    if distances and (not meta or (same_settings and any(entries.get(v) != e for v, e in used.items()))):
        kept = {v: e for v, e in entries.items() if v not in used} if same_settings else {}  # other variants stay
        write_nn_distances(record, {"n_starts": n_starts, "horizons": list(NN_HORIZONS), "runs": {**kept, **used}},
                           {**{v: recorded[v] for v in kept}, **distances})  # fmt: skip
    return distances, used


def _nn_settings(n_starts: int) -> str:
    """The key of one measurement setting in ``nn_medians_TASK.json``: medians of other settings are not comparable."""
    return f"n_starts={n_starts}, horizons={','.join(map(str, NN_HORIZONS))}"


def read_nn_medians(path: Path) -> dict[str, dict[str, dict[str, Any]]]:
    """
    The per-run medians earlier reports measured (``nn_medians_TASK.json``): setting (:func:`_nn_settings`) -> run
    name -> ``{"finished", "medians": {horizon: median or None}, "counts": {horizon: states}}``.
    """
    return dict(json.loads(path.read_text()).get("settings", {})) if path.is_file() else {}


def _medians_entry(distances: dict[int, np.ndarray], finished: float | None) -> dict[str, Any]:
    return {
        "finished": finished,
        "medians": {str(h): float(np.median(d)) if len(d) else None for h, d in distances.items()},
        "counts": {str(h): len(d) for h, d in distances.items()},
    }


def nn_median_table(
    folder: StudyFolder,
    frame: pd.DataFrame,
    results: Sequence[RunResult],
    out: Path,
    n_starts: int,
    measured: dict[str, dict[int, np.ndarray]] | None = None,
    load_models: bool = True,
) -> pd.DataFrame:
    """
    The median nearest-neighbour distance of every finished evaluation-stage run of COMBO, PnF-Qgrad and PnF-Rand
    whose model is on this machine or whose median an earlier report recorded (``nn_medians_TASK.json`` beside
    RESULTS.md, merged; medians of other settings are kept beside): one value per run, so question 4 compares the
    variants over seeds as the other questions do.

    :param measured: run name -> distances already measured by this report (the histograms' runs)
    :param load_models: measure the runs not recorded yet (False: the records only)
    :return: the tidy table's columns ``task, variant, stage, seed, finished``, ``dataset, dynamics`` (the copy and
        the fit the run trained on, so question 4 pairs only runs on the same ones) and ``nn_median_hH`` per horizon
    """
    evaluation = evaluation_stage(frame)
    measured = measured or {}
    inputs = {
        (row["task"], row["variant"], int(row["seed"])): {c: row.get(c, "") for c in ("dataset", "dynamics")}
        for _, row in evaluation.iterrows()
    }
    setting = _nn_settings(n_starts)
    rows = []
    for task in evaluation["task"].unique():
        path = out / f"nn_medians_{task}.json"
        settings = read_nn_medians(path)
        recorded = dict(settings.get(setting, {}))
        changed = False
        groups = finished_runs(evaluation, results, task)
        for variant in (BASELINE, *NN_COMPARED):
            for result in groups.get(variant, []):
                name, finished = result.spec.name, _finished_at(folder, result)
                entry = recorded.get(name)
                if entry is None or entry.get("finished") != finished:
                    distances = measured.get(name)
                    if distances is None:
                        model = load_study_model(folder, result) if load_models else None
                        if model is None:
                            continue
                        distances = unseen_state_distances(model, horizons=NN_HORIZONS, n_starts=n_starts, task=task)
                    entry = recorded[name] = _medians_entry(distances, finished)
                    changed = True
                medians = {f"nn_median_h{h}": entry["medians"].get(str(h)) for h in NN_HORIZONS}
                # the evaluation stage's label: a chosen tuning run is also a seed of the evaluation stage
                rows.append(dict(task=task, variant=variant, stage=evaluation["stage"].iloc[-1], seed=result.spec.seed,
                                 finished=True, **inputs.get((task, variant, result.spec.seed), {}),
                                 **{k: math.nan if v is None else v for k, v in medians.items()}))  # fmt: skip
        if changed:
            text = json.dumps({"settings": {**settings, setting: recorded}}, indent=1, sort_keys=True)
            write_text_atomic(path, text)
    columns = ["task", "variant", "stage", "seed", "finished", "dataset", "dynamics"]
    columns += [f"nn_median_h{h}" for h in NN_HORIZONS]
    return pd.DataFrame(rows, columns=columns)


# ---------------------------------------------------------------------------------------------------- the filter
def filter_response_candidates(frame: pd.DataFrame, results: Sequence[RunResult], task: str) -> list[RunResult]:
    """The runs whose model the filter may be probed on, best first: a finished PnF-Qgrad run (evaluation stage first,
    lowest seed), then any finished COMBOPnF run of ``task`` (its critic gives the Q-gradient direction all the same)."""
    runs = [r for group in finished_runs(frame, results, task).values() for r in group if r.spec.algo == "combo_pnf"]

    def rank(result: RunResult) -> tuple[int, int, int]:
        qgrad = result.spec.hyperparams.get("perturbation", "qgrad") == "qgrad" and "sign" not in result.spec.hyperparams
        return (not qgrad, result.spec.stage != "evaluate", result.spec.seed)

    return sorted(runs, key=rank)


#: The steps a report probes the filter with: PnF-Qgrad's raw Q-gradient step (the paper's, as the study trains), the
#: unit Q-gradient step (δmax a distance) and PnF-Rand's random unit direction. The last two move a state the same
#: distance at a δmax, so their rows set the Q-gradient's direction against a random one at equal moves, which the raw
#: step's rows (a move of |η|·|∇Q|) cannot.
REPORT_PERTURBATIONS = ("qgrad", "qgrad-unit", "random")


def _probed(response: dict[str, Any]) -> set[str]:
    """The perturbations a recorded filter response holds rows of (the seen states' row aside)."""
    return {row["perturbation"] for row in response.get("rows", [])} - {"seen"}


def best_filter_response(folder: StudyFolder, candidates: Sequence[RunResult], record: Path) -> tuple[RunResult, dict] | None:
    """
    The filter's response on the best candidate whose response an earlier report recorded (``record``) or whose model
    is on this machine (measured now and recorded). A record that probed fewer steps than
    :data:`REPORT_PERTURBATIONS` is measured again where the model is here, and shown as it is where it is not.
    """
    earlier = json.loads(record.read_text()) if record.is_file() else {}
    for result in candidates:
        finished = _finished_at(folder, result)
        recorded = earlier.get("run") == result.spec.name and earlier.get("finished") in (None, finished)
        rows = [{k: math.nan if v is None else v for k, v in row.items()} for row in earlier.get("rows", [])]
        if recorded and _probed(earlier) >= set(REPORT_PERTURBATIONS):
            return result, {**earlier, "rows": rows}
        model = load_study_model(folder, result)
        if model is not None:
            response = measure_filter_response(model, result.spec.task, perturbations=REPORT_PERTURBATIONS)
            write_text_atomic(record, response_json(response, run=result.spec.name, finished=finished))
            return result, response
        if recorded:
            return result, {**earlier, "rows": rows}
    return None


def horizon_for(task: str, horizons: dict[str, int]) -> int:
    """The measured horizon question 4 reads on ``task``: the longest of :data:`NN_HORIZONS` within its rollout length."""
    trained = horizons.get(task, max(NN_HORIZONS))
    return max((h for h in NN_HORIZONS if h <= trained), default=min(NN_HORIZONS))
