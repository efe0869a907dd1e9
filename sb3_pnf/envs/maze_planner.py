"""Waypoint planning and control for PointMaze: the expert of D4RL's Maze2D datasets.

D4RL generated ``maze2d-*`` by solving the maze grid with Q-iteration, following the resulting cell
waypoints with a PD controller and adding Gaussian action noise (σ = 0.5). The same recipe is used here
on gymnasium-robotics' PointMaze, both to *generate* the datasets (:mod:`sb3_pnf.data.collectors.maze`) and as the
noise-free "expert" whose average return is the reference maximum score (:mod:`sb3_pnf.envs.reference_scores`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

# Grid moves (row, col): up, down, left, right. The order breaks ties between equally short paths, so
# planning is deterministic.
MOVES = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)], dtype=np.int64)

Cell = tuple[int, int]


class QIterationPlanner:
    """
    Shortest paths between the free cells of a maze grid, by Q-iteration (as D4RL's ``q_iteration.py``).

    Transitions are deterministic moves to one of the four neighbouring cells (a move into a wall keeps the
    cell); entering the goal gives reward 1 and ends the episode. With γ < 1 the greedy policy of the fixed
    point follows a shortest path. Q-tables are computed once per goal cell and cached.

    :param maze_map: the maze layout as gymnasium-robotics stores it: a list of rows, ``1`` for a wall and
        anything else (``0``, ``"r"``, ``"g"``, ``"c"``) for a free cell.
    :param gamma: discount of the Q-iteration; any value in (0, 1) gives shortest paths.
    """

    def __init__(self, maze_map: Sequence[Sequence[Any]], gamma: float = 0.99) -> None:
        self.walls = np.array([[cell == 1 for cell in row] for row in maze_map], dtype=bool)
        self.n_rows, self.n_cols = self.walls.shape
        self.gamma = gamma
        self.free_cells: list[Cell] = [(int(i), int(j)) for i, j in zip(*np.nonzero(~self.walls), strict=True)]
        self._index = {cell: k for k, cell in enumerate(self.free_cells)}
        # next_state[s, a]: index of the cell reached from free cell s with move a
        self.next_state = np.empty((len(self.free_cells), len(MOVES)), dtype=np.int64)
        for s, (i, j) in enumerate(self.free_cells):
            for a, (di, dj) in enumerate(MOVES):
                target = (i + di, j + dj)
                self.next_state[s, a] = self._index.get(target, s)
        self._q_cache: dict[Cell, np.ndarray] = {}

    def is_free(self, cell: Cell) -> bool:
        """Whether ``cell`` is inside the grid and not a wall."""
        i, j = cell
        return 0 <= i < self.n_rows and 0 <= j < self.n_cols and not self.walls[i, j]

    def q_values(self, goal: Cell) -> np.ndarray:
        """Converged Q-table of shape (n_free_cells, 4) for reaching ``goal``."""
        goal = (int(goal[0]), int(goal[1]))
        if goal not in self._index:
            raise ValueError(f"Goal cell {goal} is a wall or outside the maze.")
        if goal not in self._q_cache:
            g = self._index[goal]
            reward = (self.next_state == g).astype(np.float64)
            not_done = (self.next_state != g).astype(np.float64)
            q = np.zeros_like(reward)
            # Values propagate one cell per sweep: the number of free cells bounds the sweeps needed.
            for _ in range(len(self.free_cells) + 1):
                q_new = reward + self.gamma * not_done * q.max(axis=1)[self.next_state]
                if np.array_equal(q_new, q):
                    break
                q = q_new
            self._q_cache[goal] = q
        return self._q_cache[goal]

    def next_cell(self, cell: Cell, goal: Cell) -> Cell:
        """The neighbour of ``cell`` on a shortest path to ``goal`` (``goal`` itself when already there)."""
        cell, goal = (int(cell[0]), int(cell[1])), (int(goal[0]), int(goal[1]))
        if cell == goal:
            return goal
        if cell not in self._index:
            raise ValueError(f"Cell {cell} is a wall or outside the maze.")
        s = self._index[cell]
        q = self.q_values(goal)[s]
        if q.max() <= 0.0:
            raise ValueError(f"Goal cell {goal} cannot be reached from {cell}.")
        return self.free_cells[self.next_state[s, int(np.argmax(q))]]

    def path(self, start: Cell, goal: Cell) -> list[Cell]:
        """Shortest path of cells from ``start`` to ``goal``, both included."""
        cells = [(int(start[0]), int(start[1]))]
        goal = (int(goal[0]), int(goal[1]))
        while cells[-1] != goal:
            cells.append(self.next_cell(cells[-1], goal))
            if len(cells) > len(self.free_cells):  # pragma: no cover - guarded by q.max() > 0 above
                raise RuntimeError("Planner loop: the Q-table did not converge.")
        return cells


class WaypointController:
    """
    D4RL's Maze2D expert: follow the planner's cell centres with a PD controller, then go to the goal.

    ``a = clip(p_gain · (waypoint − position) + d_gain · velocity, −1, 1)``, with D4RL's gains
    ``p_gain = 10``, ``d_gain = −1``. The plan is recomputed whenever the goal moves (goal resampling in the
    continuing task) or noise pushes the ball off the planned cells, so the controller stays valid under the
    σ = 0.5 action noise of the dataset recipe.

    It accepts PointMaze observations in both layouts: the Dict of the raw env and the flat vector of
    :class:`gymnasium.wrappers.FlattenObservation` (``[achieved_goal, desired_goal, observation]``).

    :param maze: the env's :class:`gymnasium_robotics.envs.maze.maze_v4.Maze` (``env.unwrapped.maze``),
        which converts between cells and coordinates.
    :param p_gain: proportional gain on the position error.
    :param d_gain: gain on the velocity (negative: damping).
    :param waypoint_threshold: distance to a cell centre at which the next waypoint is taken.
    """

    def __init__(self, maze: Any, p_gain: float = 10.0, d_gain: float = -1.0, waypoint_threshold: float = 0.1) -> None:
        self.maze = maze
        self.planner = QIterationPlanner(maze.maze_map)
        self.p_gain = p_gain
        self.d_gain = d_gain
        self.waypoint_threshold = waypoint_threshold
        self.reset()

    def reset(self) -> None:
        """Forget the current plan (call at episode start; a new goal also triggers replanning)."""
        self._goal: np.ndarray | None = None
        self._cells: list[Cell] = []
        self._k = 0

    def cell_of(self, xy: np.ndarray) -> Cell:
        """The free cell containing ``xy``; the nearest free cell if rounding puts it in a wall."""
        i, j = (int(v) for v in self.maze.cell_xy_to_rowcol(np.asarray(xy)))
        if self.planner.is_free((i, j)):
            return (i, j)
        centres = np.array([self.maze.cell_rowcol_to_xy(np.array(c)) for c in self.planner.free_cells])
        return self.planner.free_cells[int(np.argmin(np.linalg.norm(centres - xy, axis=1)))]

    @staticmethod
    def split_observation(obs: np.ndarray | dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(position, velocity, goal)`` from a Dict or a flattened PointMaze observation."""
        if isinstance(obs, dict):
            state = np.asarray(obs["observation"], dtype=np.float64)
            return state[:2], state[2:4], np.asarray(obs["desired_goal"], dtype=np.float64)
        flat = np.asarray(obs, dtype=np.float64)
        if flat.shape[-1] != 8:
            raise ValueError(
                f"Expected a flattened PointMaze observation of 8 values ([achieved_goal, desired_goal, observation]), "
                f"got shape {flat.shape}."
            )
        return flat[4:6], flat[6:8], flat[2:4]

    def _replan(self, position: np.ndarray, goal: np.ndarray) -> None:
        self._goal = goal.copy()
        self._cells = self.planner.path(self.cell_of(position), self.cell_of(goal))
        # Waypoint 0 is the current cell: start from the next one unless the ball is already in the goal cell.
        self._k = min(1, len(self._cells) - 1)

    def waypoint(self, position: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The point the controller steers to now (updates the plan as a side effect)."""
        if self._goal is None or np.linalg.norm(goal - self._goal) > 1e-6:
            self._replan(position, goal)
        else:
            cell = self.cell_of(position)
            if cell not in self._cells[max(self._k - 1, 0) :]:
                self._replan(position, goal)  # noise pushed the ball off the plan
        # Advance past every cell centre already reached (the goal cell's waypoint is the goal itself).
        while self._k < len(self._cells) - 1:
            centre = self.maze.cell_rowcol_to_xy(np.array(self._cells[self._k]))
            if np.linalg.norm(centre - position) > self.waypoint_threshold:
                return centre
            self._k += 1
        return goal

    def __call__(self, obs: np.ndarray | dict[str, np.ndarray]) -> np.ndarray:
        """Noise-free action in ``[-1, 1]^2`` for one (Dict or flat) observation."""
        position, velocity, goal = self.split_observation(obs)
        target = self.waypoint(position, goal)
        action = self.p_gain * (target - position) + self.d_gain * velocity
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """SB3 ``predict`` interface (single env), so ``evaluate_policy`` can run the expert."""
        if episode_start is not None and np.any(episode_start):
            self.reset()
        obs = observation
        if not isinstance(obs, dict) and np.ndim(obs) == 2:
            return self(obs[0])[None], state
        if isinstance(obs, dict) and np.ndim(obs["observation"]) == 2:
            return self({k: v[0] for k, v in obs.items()})[None], state
        return self(obs), state
