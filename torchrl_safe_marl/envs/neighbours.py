"""Neighbours without all pairs: k-d trees over each world's points, exact results.

At swarm sizes (hundreds to thousands of agents) the contacts, the collision counts,
the constraints and the local observations must not look at all ``N²`` pairs. Each
world's points go into a ``scipy.spatial.cKDTree`` (built once per state and kind of
point, :meth:`.World.memo`), which returns a few candidates per point; the
quantities themselves are then computed on the candidates with the same formulas as
the all-pairs code, so the results are the same:

* :func:`pairs_within` gives every pair closer than a cutoff (the tree's distances
  are only used to find candidates: each pair is kept by the caller's own
  distance, so a pair exactly at the cutoff is treated as the all-pairs code treats
  it);
* :func:`k_nearest` gives the ``k`` nearest points, nearest first with equal
  distances in index order (a stable sort's order), and checks that no point left
  out could be as near: it asks the tree for more until the ``k``-th distance is
  strictly below the nearest distance the tree did not return.

Where all pairs are faster (small ``N``: building trees is a Python loop over the
worlds) the callers keep the all-pairs code; :func:`use_tree` says which, by the
number of points and the world's ``neighbour_search`` mode.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree

NeighbourSearch = Literal["auto", "all_pairs", "tree"]
NEIGHBOUR_SEARCHES: tuple[str, ...] = ("auto", "all_pairs", "tree")
TREE_MIN_POINTS = 96  # "auto" searches trees from this many points a world on
_SLACK = 1e-9  # the tree's distances may differ from ours by rounding


def use_tree(n_points: int, mode: str = "auto") -> bool:
    """Whether the neighbours of ``n_points`` points a world are found by trees.

    Raises:
        ValueError: for an unknown ``mode``.
    """
    if mode not in NEIGHBOUR_SEARCHES:
        raise ValueError(f"neighbour_search must be one of {NEIGHBOUR_SEARCHES}, got {mode!r}")
    return mode == "tree" or (mode == "auto" and n_points >= TREE_MIN_POINTS)


def trees(points: np.ndarray) -> list[cKDTree]:
    """One k-d tree per world of ``points`` ``[B, N, D]``."""
    return [cKDTree(np.ascontiguousarray(world_points)) for world_points in points]


def distances_of(
    points: np.ndarray, others: np.ndarray, index: np.ndarray, world: np.ndarray | None = None
) -> np.ndarray:
    """``‖others[j] − points[i]‖`` for index pairs, squares added in coordinate order
    (as :func:`.local_observation.pairwise_distances`).

    Args:
        points: ``[B, N, D]``.
        others: ``[B, M, D]``.
        index: ``[B, N, C]`` indices into ``others`` (or, with ``world``, flat pairs).
        world: with flat pairs, the world of each pair; ``index`` is then ``(i, j)``,
            two arrays ``[P]``.
    """
    if world is None:
        rows = np.arange(points.shape[0])[:, None, None]
        offsets = others[rows, index] - points[:, :, None, :]  # [B, N, C, D]
    else:
        rows, cols = index
        offsets = others[world, cols] - points[world, rows]  # [P, D]
    total = offsets[..., 0] * offsets[..., 0]
    for d in range(1, offsets.shape[-1]):  # in coordinate order, as np.linalg.norm
        total += offsets[..., d] * offsets[..., d]
    return np.sqrt(total)


@dataclass
class Pairs:
    """Pairs of points of the same world, each unordered pair once: ``world``,
    ``first`` and ``second`` (``first < second``), each ``[P]``."""

    world: np.ndarray
    first: np.ndarray
    second: np.ndarray

    def both_ways(self) -> Pairs:
        """Each unordered pair as ``(i, j)`` and as ``(j, i)``."""
        return Pairs(
            np.concatenate([self.world, self.world]),
            np.concatenate([self.first, self.second]),
            np.concatenate([self.second, self.first]),
        )


def pairs_within(forest: list[cKDTree], cutoff: float) -> Pairs:
    """Every unordered pair of each world within ``cutoff`` (candidates: a caller keeps
    those its own distance admits).

    Args:
        forest: one tree per world (:func:`trees`).
        cutoff: the largest distance of interest; pairs up to ``cutoff`` plus a
            rounding slack are returned.
    """
    radius = cutoff * (1 + _SLACK) + _SLACK
    found = [tree.query_pairs(radius, output_type="ndarray") for tree in forest]
    world = np.repeat(np.arange(len(forest)), [len(pairs) for pairs in found])
    stacked = np.concatenate(found).astype(np.intp)  # [P, 2]
    return Pairs(world, stacked[:, 0], stacked[:, 1])


Candidates = tuple[np.ndarray, np.ndarray]  # the trees' distances and indices [B, N, C]


def tree_candidates(forest: list[cKDTree], points: np.ndarray, count: int) -> Candidates:
    """Each point's ``count`` nearest points of its world's tree (itself among them when
    the tree holds ``points``): the trees' distances and the indices ``[B, N, count]``."""
    found, index = zip(*(_query(tree, queries, count) for tree, queries in zip(forest, points)))
    return np.stack(found), np.stack(index)


DistanceOf = Callable[[int, np.ndarray, np.ndarray], np.ndarray]


def nearest_by(
    forest: list[cKDTree],
    points: np.ndarray,
    k: int,
    distance: DistanceOf,
    reach: np.ndarray | None = None,
    first: Candidates | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` tree points nearest to each point by a distance of the caller's.

    Nearest first, equal distances in index order (a stable sort's order over all
    points). The distance must be at least the Euclidean distance of the two points
    less ``reach`` of the query point: the candidates the trees return nearest by
    position then hold the answer as soon as its ``k``-th distance is below the
    nearest position left out, less the reach; a row that is not yet sure asks for
    twice as many (at last every point of its world).

    Args:
        forest: one tree per world (:func:`trees`) over ``M`` points.
        points: the query points ``[B, N, D]``.
        k: how many, at most the points at a finite distance.
        distance: ``distance(env, rows, candidates)``: the exact distances ``[r, C]``
            of the query points ``rows`` of world ``env`` to their candidates
            ``[r, C]`` (``inf`` for excluded pairs, such as a point and itself).
        reach: ``[B, N]``, the most by which ``distance`` falls short of the
            Euclidean distance (``None``: not at all).
        first: the trees' first candidates (:func:`tree_candidates`), when a caller
            has them already.

    Returns:
        the indices ``[B, N, k]`` and their distances ``[B, N, k]``.
    """
    num_envs, n_points, _ = points.shape
    index = np.empty((num_envs, n_points, k), dtype=np.intp)
    chosen_distance = np.empty((num_envs, n_points, k))
    for env, tree in enumerate(forest):
        n_others = tree.n
        rows = np.arange(n_points)
        if first is None:
            asked = min(k + 3, n_others)
            found, cand = _query(tree, points[env], asked)
        else:
            found, cand = first[0][env], first[1][env]
            asked = cand.shape[-1]
        while True:
            exact = distance(env, rows, cand)  # [r, C]
            order = _by_distance_then_index(exact, cand, k)
            chosen = np.take_along_axis(exact, order, -1)  # [r, k]
            # every point left out is at least found[:, -1] away (up to the tree's rounding)
            bound = found[:, -1] * (1 - _SLACK) - _SLACK
            if reach is not None:
                bound = bound - reach[env, rows]
            complete = (chosen[:, -1] < bound) | np.isposinf(bound)  # inf: every point seen
            index[env, rows[complete]] = np.take_along_axis(cand, order, -1)[complete]
            chosen_distance[env, rows[complete]] = chosen[complete]
            rows = rows[~complete]
            if not len(rows):
                break
            asked = min(2 * asked, n_others)
            found, cand = _query(tree, points[env, rows], asked)
    return index, chosen_distance


def _by_distance_then_index(distance: np.ndarray, index: np.ndarray, k: int) -> np.ndarray:
    """Positions of the ``k`` smallest ``distance`` of each row, ordered by distance and
    equal distances by ``index``, ``[r, k]``.

    A stable sort of the distances orders equal ones by position; the rows where two
    of the first ``k + 1`` are equal are sorted again by (distance, index).
    """
    order = np.argsort(distance, axis=-1, kind="stable")
    head = np.take_along_axis(distance, order[:, : k + 1], -1)  # [r, k + 1]
    tied = (head[:, 1:] == head[:, :-1]).any(-1)
    if tied.any():
        order[tied] = np.lexsort((index[tied], distance[tied]), axis=-1)
    return order[:, :k]


def k_nearest(
    forest: list[cKDTree],
    points: np.ndarray,
    k: int,
    first: Candidates | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` other points nearest to each point of ``points`` ``[B, N, D]`` (the
    points of the trees), nearest first, equal distances in index order: the same
    as a stable ``argsort`` of all distances.

    Returns:
        indices ``[B, N, k]`` and distances ``[B, N, k]``.
    """

    def euclidean(env: int, rows: np.ndarray, cand: np.ndarray) -> np.ndarray:
        exact = distances_of(points[env : env + 1, rows], points[env : env + 1], cand[None])[0]
        exact[cand == rows[:, None]] = np.inf
        return exact

    return nearest_by(forest, points, k, euclidean, first=first)


def _query(tree: cKDTree, queries: np.ndarray, asked: int) -> tuple[np.ndarray, np.ndarray]:
    """The tree's ``asked`` nearest points of each query, distances and indices
    ``[r, asked]``; every point (at a bound of ``inf``) once ``asked`` reaches them all."""
    if asked >= tree.n:
        cand = np.broadcast_to(np.arange(tree.n), (len(queries), tree.n))
        return np.full(cand.shape, np.inf), np.ascontiguousarray(cand)
    found, cand = tree.query(queries, k=asked)
    return found.reshape(len(queries), asked), cand.reshape(len(queries), asked)
