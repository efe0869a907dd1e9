"""The front pages cannot rot: the README's example runs as written, and what they quote from the latest study is the
study's own text.

The example is the first ```python block under the README's "## Example" heading. It runs unchanged, after a prelude
that only makes it small:

* the task's dataset is already on disk: a 2 000-step dataset made with the task's own recipe, stored under the id
  that the example's ``dataset="pointmaze-umaze-v0"`` resolves to, in a temporary Minari folder;
* ``COMBOPnF`` gets the suite's tiny networks, dynamics and rollout sizes on top of the example's own arguments, and
  ``learn`` runs at most 200 gradient steps;
* the working directory is a temporary folder (the example saves a model zip there).
"""

from __future__ import annotations

import re
import traceback
from pathlib import Path

import pytest
from conftest import TINY_KWARGS

from sb3_pnf import COMBOPnF
from sb3_pnf.data.store import collect, dataset_id_for

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
STUDY_RESULTS = ROOT / "results" / "cpu-v3" / "RESULTS.md"
EXAMPLE_HEADING = "## Example"
TASK = "pointmaze-umaze-v0"
MAX_STEPS = 200


def python_block_under(path: Path, heading: str) -> tuple[int, str]:
    """The first ```python block after ``heading`` in a Markdown file: (its first code line's number, its code)."""
    lines = path.read_text(encoding="utf-8").splitlines()
    try:
        start = lines.index(heading)
    except ValueError:
        pytest.fail(f"{path.name} has no {heading!r} heading: the example test looks for its first python block there.")
    for i in range(start + 1, len(lines)):
        if lines[i].startswith("## ") and i > start:
            break
        if lines[i].strip() == "```python":
            end = lines.index("```", i + 1)
            return i + 2, "\n".join(lines[i + 1 : end]) + "\n"
    pytest.fail(f"{path.name} has no ```python block under {heading!r}.")


@pytest.fixture
def small_example(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """The prelude of the module docstring: a tiny dataset on disk, tiny sizes, a temporary working directory."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    collect(TASK, steps=2000, dataset_id=dataset_id_for(TASK), verbose=0)
    init, learn = COMBOPnF.__init__, COMBOPnF.learn

    def small_init(self, *args, **kwargs):
        init(self, *args, **{**kwargs, **TINY_KWARGS, "rollout_batch_size": 200, "cql_n_actions": 2})

    def short_learn(self, total_timesteps, *args, **kwargs):
        return learn(self, min(int(total_timesteps), MAX_STEPS), *args, **kwargs)

    monkeypatch.setattr(COMBOPnF, "__init__", small_init)
    monkeypatch.setattr(COMBOPnF, "learn", short_learn)
    monkeypatch.chdir(tmp_path)


@pytest.mark.slow
def test_readme_example_runs_as_written(small_example, one_torch_thread):
    first_line, code = python_block_under(README, EXAMPLE_HEADING)
    where = f"README.md, the python block at line {first_line} under {EXAMPLE_HEADING!r}"
    namespace: dict = {"__name__": "__readme__"}
    try:  # padded with blank lines, so a traceback names the README's own line numbers
        exec(compile("\n" * (first_line - 1) + code, str(README), "exec"), namespace)
    except Exception as error:  # any failure of the example fails the test, naming the block
        pytest.fail(f"{where} failed: {type(error).__name__}: {error}\n{traceback.format_exc()}")
    model = namespace.get("model")
    assert isinstance(model, COMBOPnF), f"{where}: expected it to leave a COMBOPnF in `model`"
    assert model.num_timesteps == MAX_STEPS, f"{where}: the loaded model should carry the trained steps"
    assert (Path.cwd() / "combo_pnf_umaze.zip").is_file(), f"{where}: expected it to save combo_pnf_umaze.zip"
    assert namespace["env"].action_space.contains(namespace["action"]), f"{where}: predict gave an invalid action"


def quoted_lines(path: Path) -> list[str]:
    """The Markdown block-quote lines of a page (``> ...``), without the marker."""
    return [line[2:] for line in path.read_text(encoding="utf-8").splitlines() if line.startswith("> ")]


@pytest.mark.parametrize("page", ["README.md", "docs/algorithms/combo_pnf.md"])
def test_quotes_of_the_latest_study_are_its_own_lines(page):
    study = set(STUDY_RESULTS.read_text(encoding="utf-8").splitlines())
    quotes = quoted_lines(ROOT / page)
    assert quotes, f"{page} quotes no line of {STUDY_RESULTS.relative_to(ROOT)}"
    for quote in quotes:
        assert quote in study, f"{page} quotes a line that {STUDY_RESULTS.relative_to(ROOT)} does not have: {quote!r}"


CELL = re.compile(r"-?\d+\.\d+ ± \d+\.\d+ \(\d+\)")  # "42.9 ± 1.5 (5)": the report's mean ± s.e. (seeds)


@pytest.mark.parametrize("page", ["docs/algorithms/combo.md", "docs/algorithms/combo_pnf.md"])
def test_algorithm_pages_results_are_the_studys_table_cells(page):
    """Each result cell of an algorithm page's task rows is a cell of the same task's row in the study's report."""
    report_rows: dict[str, list[str]] = {}
    for line in STUDY_RESULTS.read_text(encoding="utf-8").splitlines():
        if line.startswith("| ") and line.count("|") > 2:
            report_rows.setdefault(line.split("|")[1].strip(), []).append(line)
    checked = 0
    for line in (ROOT / page).read_text(encoding="utf-8").splitlines():
        task = line.split("|")[1].strip() if line.startswith("| ") else ""
        if task not in report_rows:
            continue
        for cell in CELL.findall(line):
            assert any(cell in row for row in report_rows[task]), f"{page}: {task} {cell!r} is not in the study's report"
            checked += 1
    assert checked, f"{page}: no result cell of the study's report found"
