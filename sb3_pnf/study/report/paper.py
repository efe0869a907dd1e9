"""
What the paper reports on each task, to read a study's Table 1 against: its Table 1 numbers (D4RL score, mean ± s.e.
over 6 seeds) for the MuJoCo tasks, and its own words for the Maze2D and Adroit Pen tasks, which it shows only as a
figure. Keyed by D4RL's dataset name (:attr:`sb3_pnf.envs.tasks.Task.d4rl_name`), so any study's task that recreates
one of those datasets finds its line. Source: "Exploiting Generalization in Offline Reinforcement Learning via Unseen
State Augmentations", Table 1 and Section 5; where it names a variant by a macro, the name is in brackets.
"""

from __future__ import annotations

from dataclasses import dataclass

#: What the paper's Table 1 measured, as the report names it above the table.
TABLE1_SETTING = (
    "the paper's Table 1: D4RL score, mean ± s.e. over 6 seeds, on D4RL's v2 datasets, PnF-Qgrad tuned on "
    "walker2d-medium-replay and transferred to the other rows"
)
#: The columns of the paper's Table 1, left to right.
TABLE1_COLUMNS = ("COMBO (Yu et al.)", "COMBO (the paper's implementation)", "PnF-Qgrad")


@dataclass(frozen=True)
class PaperResult:
    """The paper's numbers on one dataset (``scores``: mean and s.e. per :data:`TABLE1_COLUMNS`) or its words."""

    dataset: str
    scores: tuple[tuple[float, float], ...] | None = None
    words: str | None = None
    #: the dataset the paper tuned PnF on for this one (its Table 1 on walker2d medium-replay; its Figure 3 caption:
    #: "Hyperparameters are tuned on Maze2D-v1 Medium for the Maze2D tasks and Pen-v1 Human for the Adroit Pen tasks")
    tuned_on: str = "Walker2D-v2 Medium-Replay"


#: The paper's own caveat on transferring the tuned configuration (its "Hyperparameter Sensitivity" paragraph).
TRANSFER_CAVEAT = (
    "while we do observe statistically significant improvement in performance on the same environment where "
    "hyperparameter values were tuned, we don't see a complete replication of this trend when transferring "
    "hyperameters [sic] to other tasks"
)


#: Its words on the two smaller mazes (its macros for the variants' names in brackets).
MAZE_SMALL = (
    "[PnF-Rand] performs poorly on the Maze2D-v1 Medium and Maze2D-v1 Umaze tasks where [COMBO] and [PnF-Qgrad] "
    "perform comparably"
)


#: Its words on the pen's cloned and expert data.
PEN_POOR = "we find that all methods including baselines perform poorly"
#: Where it tuned PnF for the mazes and the pen (its Figure 3 caption).
MAZE, PEN = "Maze2D-v1 Medium", "Pen-v1 Human"


def _table1(dataset: str, *cells: tuple[float, float]) -> PaperResult:
    return PaperResult(dataset, scores=cells)


#: The paper's Table 1, left to right: COMBO as reported by Yu et al., the implementation it builds on, PnF-Qgrad.
PAPER_RESULTS: dict[str, PaperResult] = {
    "halfcheetah-random-v2": _table1("HalfCheetah-v2 Random", (38.8, 3.7), (14.5, 6.4), (-1.5, 0.5)),
    "hopper-random-v2": _table1("Hopper-v2 Random", (17.9, 1.4), (4.7, 1.8), (4.6, 2.6)),
    "walker2d-random-v2": _table1("Walker2D-v2 Random", (7.0, 3.6), (7.6, 1.4), (5.1, 1.8)),
    "halfcheetah-medium-v2": _table1("HalfCheetah-v2 Medium", (54.2, 1.5), (62.6, 1.3), (41.2, 4.5)),
    "hopper-medium-v2": _table1("Hopper-v2 Medium", (97.2, 2.2), (61.0, 0.4), (51.6, 15.5)),
    "walker2d-medium-v2": _table1("Walker2D-v2 Medium", (81.9, 2.8), (34.2, 0.0), (70.4, 2.0)),
    "halfcheetah-medium-replay-v2": _table1("HalfCheetah-v2 Medium-Replay", (55.1, 1.0), (53.0, 6.1), (41.0, 3.8)),
    "hopper-medium-replay-v2": _table1("Hopper-v2 Medium-Replay", (89.5, 1.8), (41.3, 11.3), (34.5, 19.1)),
    "walker2d-medium-replay-v2": _table1("Walker2D-v2 Medium-Replay", (56.0, 8.6), (32.1, 25.7), (70.9, 4.3)),
    "halfcheetah-medium-expert-v2": _table1("HalfCheetah-v2 Medium-Expert", (90.0, 5.6), (37.6, 0.0), (86.4, 3.5)),
    "hopper-medium-expert-v2": _table1("Hopper-v2 Medium-Expert", (111.1, 2.9), (34.6, 30.4), (18.7, 4.6)),
    "walker2d-medium-expert-v2": _table1("Walker2D-v2 Medium-Expert", (103.3, 5.6), (48.3, 68.0), (54.2, 25.5)),
    "pen-human-v1": PaperResult("Pen-v1 Human", words="[PnF-Qgrad] significantly outperforms baselines", tuned_on=PEN),
    "pen-cloned-v1": PaperResult("Pen-v1 Cloned", words=PEN_POOR, tuned_on=PEN),
    "pen-expert-v1": PaperResult("Pen-v1 Expert", words=PEN_POOR, tuned_on=PEN),
    "maze2d-umaze-v1": PaperResult("Maze2D-v1 Umaze", words=MAZE_SMALL, tuned_on=MAZE),
    "maze2d-medium-v1": PaperResult("Maze2D-v1 Medium", words=MAZE_SMALL, tuned_on=MAZE),
    "maze2d-large-v1": PaperResult(
        "Maze2D-v1 Large",
        words="we find an improvement over [COMBO] for both [PnF-Qgrad] and [PnF-Rand] on the Maze2D-v1 Large task",
        tuned_on=MAZE,
    ),
}


def paper_result(d4rl_name: str | None) -> PaperResult | None:
    """The paper's result on a D4RL dataset, None where it reports none (or the task has no D4RL counterpart)."""
    return PAPER_RESULTS.get(d4rl_name) if d4rl_name else None


#: The paper's words on the dataset Q over training (its Section 5.1, "Average Dataset Q-value").
PAPER_Q_WORDS = (
    "throughout the 500 epochs of policy training, average dataset Q-value is significantly lower for COMBO PnF in "
    "comparison to COMBO"
)
