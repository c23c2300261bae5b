"""Free joint-space routes round a blocked straight move: the vias OPS's free-space moves pass through.

`free(q_a, q_b)` is the caller's check of one straight joint-space move (OPS: `OpsPlanner._free`, the
modelled stems where the camera looked, the row's front elsewhere). Two searches, cheap first:

- `lattice_route`: the shortest route that moves one joint group at a time through start, goal and
  tucked-up values: the way round an elbow flip or a base turn past the row, with few, simple moves.
- `sampled_route`: RRT-Connect (Kuffner and LaValle, 2000) between the two configurations, then
  shortcut: found where the arm must pull in while it turns (moves of several groups at once), which
  the lattice cannot express. Hand-written rather than OMPL's: a seeded generator per call keeps a
  plan a pure function of its inputs (OMPL seeds once per process), and the move checks are OPS's own
  vectorised ones, called with whole segments rather than one state at a time.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.sparse.csgraph import dijkstra

FloatArray = NDArray[np.float64]
MoveCheck = Callable[[FloatArray, FloatArray], bool]

TUCKED_WRISTS = (np.radians([-90.0, -90.0]), np.radians([90.0, 90.0]))  # q4, q5 with the tool up, the arm straight up
_VIA_COST = 0.3  # rad of joint travel a further via of a lattice route is worth
_LATTICE_TRIES = 40  # routes the lattice search checks before it gives up
_SAMPLED_STEP = 0.6  # rad: the longest step (any joint) a sampled tree grows by
_SAMPLED_MOVES = 240  # moves a sampled search checks at most
_SEED = 0  # every sampled search starts from the same random state: the same inputs, the same route


def lattice_route(q_a: FloatArray, q_b: FloatArray, free: MoveCheck) -> list[FloatArray] | None:
    """Vias of the shortest free joint-space route from q_a to q_b that moves one joint group at a time
    (the base; the shoulder; the elbow; the wrist), each group at its start value, its goal value or
    tucked (shoulder and elbow at zero, the wrist in a `TUCKED_WRISTS` posture: the arm straight up,
    the tool pointing up, within a few centimetres of the base's axis whatever the base angle). Lazy
    search: the shortest route (largest joint travel per move plus `_VIA_COST` per move) is checked
    move by move, a blocked move removed, until one is free or none is left (None), at most
    `_LATTICE_TRIES` times."""
    groups = ((0,), (1,), (2,), (3, 4, 5))
    for wrist in sorted(TUCKED_WRISTS, key=lambda w: float(np.abs(q_a[3:5] - w).sum() + np.abs(q_b[3:5] - w).sum())):
        tucked = np.array([q_a[0], 0.0, 0.0, wrist[0], wrist[1], q_a[5]])
        values = [[q_a[list(g)], q_b[list(g)]] + ([tucked[list(g)]] if i else []) for i, g in enumerate(groups)]
        nodes = list(itertools.product(*(range(len(v)) for v in values)))  # node 0: q_a, node 1: q_b's groups...
        q = np.array([np.concatenate([values[g][v] for g, v in enumerate(node)]) for node in nodes])
        goal = nodes.index((1, 1, 1, 1))
        one_group = (np.array(nodes)[:, None] != np.array(nodes)[None]).sum(axis=-1) == 1
        # Move costs; 0 is no move (scipy's dense graphs), so every move costs at least _VIA_COST.
        cost = np.where(one_group, np.max(np.abs(q[:, None] - q[None]), axis=-1) + _VIA_COST, 0.0)
        for _ in range(_LATTICE_TRIES):
            route = _shortest(cost, goal)
            if route is None:
                break
            for x, y in itertools.pairwise(route):
                if not free(q[x], q[y]):
                    cost[x, y] = 0.0
                    break
            else:
                return [q[node] for node in route[1:-1]]
    return None


def _shortest(cost: FloatArray, goal: int) -> list[int] | None:
    """The cheapest route of moves (`cost[i, j]` > 0) from node 0 to `goal`, by Dijkstra; None if there is none."""
    distances, predecessors = dijkstra(cost, indices=[0], return_predecessors=True)
    distance, previous = distances[0], predecessors[0]
    if not np.isfinite(distance[goal]):
        return None
    route = [goal]
    while route[-1] != 0:
        route.append(int(previous[route[-1]]))
    return route[::-1]


class _Tree:
    """A tree of configurations grown from a root, each node knowing its parent."""

    def __init__(self, root: FloatArray) -> None:
        self.nodes = [root]
        self.parents = [-1]
        self._stacked = root[None]

    def nearest(self, q: FloatArray) -> int:
        return int(np.argmin(np.linalg.norm(self._stacked - q, axis=1)))

    def add(self, q: FloatArray, parent: int) -> int:
        self.nodes.append(q)
        self.parents.append(parent)
        self._stacked = np.vstack((self._stacked, q))
        return len(self.nodes) - 1

    def branch(self, index: int) -> list[FloatArray]:
        """The configurations from node `index` back to the root."""
        out = []
        while index >= 0:
            out.append(self.nodes[index])
            index = self.parents[index]
        return out


def sampled_route(
    q_a: FloatArray,
    q_b: FloatArray,
    free: MoveCheck,
    lower: ArrayLike,
    upper: ArrayLike,
    max_moves: int = _SAMPLED_MOVES,
) -> list[FloatArray] | None:
    """Vias of a free route from q_a to q_b found by RRT-Connect inside the joint box [lower, upper], then
    shortcut (`_shortcut`); None when `max_moves` move checks found none. Deterministic: seeded per call."""
    rng = np.random.default_rng(_SEED)
    lo, hi = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    start = _Tree(q_a)
    trees = (start, _Tree(q_b))  # grown in turn; trees[0] is the one grown next
    checks = 0

    def grow(tree: _Tree, target: FloatArray) -> tuple[int | None, bool]:
        """One step of at most `_SAMPLED_STEP` from the nearest node toward `target`: the new node (None if
        blocked) and whether it is the target."""
        nonlocal checks
        near = tree.nearest(target)
        delta = target - tree.nodes[near]
        length = float(np.max(np.abs(delta)))
        reached = length <= _SAMPLED_STEP
        q = target if reached else tree.nodes[near] + delta * (_SAMPLED_STEP / length)
        checks += 1
        if not free(tree.nodes[near], q):
            return None, False
        return tree.add(q, near), reached

    while checks < max_moves:
        grown, other = trees
        new, _ = grow(grown, rng.uniform(lo, hi))
        if new is not None:
            target = grown.nodes[new]
            while checks < max_moves:  # connect: the other tree steps toward the new node until blocked
                step, reached = grow(other, target)
                if step is None:
                    break
                if reached:  # the trees meet at `target`: root of `grown` -> target -> root of `other`
                    route = grown.branch(new)[::-1] + other.branch(step)[1:]
                    if grown is not start:
                        route = route[::-1]
                    return _shortcut(route, free)[1:-1]
        trees = (other, grown)
    return None


def _shortcut(route: list[FloatArray], free: MoveCheck) -> list[FloatArray]:
    """The route with vias skipped where a straight move is free: from each kept configuration, on to the
    furthest one it reaches straight."""
    kept, i = [route[0]], 0
    while i < len(route) - 1:
        j = next(k for k in range(len(route) - 1, i, -1) if k == i + 1 or free(route[i], route[k]))
        kept.append(route[j])
        i = j
    return kept
