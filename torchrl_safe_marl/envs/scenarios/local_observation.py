"""Local (partial) observations: the nearest entities, within a radius, in fixed slots.

The batched form of mpe2's partial observability
(``mpe2/_mpe_utils/partial_observability.py``, used by ``simple_spread_v4``). For each
agent and each kind of entity (other agents, landmarks, obstacles …):

* entities farther than ``radius`` are hidden (``‖p_e − p_i‖ ≤ radius`` is visible);
* of the visible ones, the ``num_neighbors`` nearest are observed;
* ``knn_mode="compact"``: the observed entities fill slots nearest first, and the
  slots left over (``num_neighbors`` slots, or one per entity with a radius only) are
  zeros; ``knn_mode="masked"``: the slots are the full observation's, one per entity
  in entity order, zeros for the entities not observed.

With neither a count nor a radius every entity is observed in entity order, the full
observation, in both modes. Distances are ``np.linalg.norm`` of ``p_e − p_i`` as in
mpe2's ``nearest_entities``. Equal distances are ordered by entity index (a stable
sort); mpe2's ``np.argsort`` leaves their order to numpy's unstable default sort, so
the two agree whenever no two distances are exactly equal.
"""

from __future__ import annotations

from dataclasses import dataclass
from numbers import Integral, Real
from typing import Literal

import numpy as np

from torchrl_safe_marl.envs.world import squared_norm

KNNMode = Literal["compact", "masked"]
KNN_MODES: tuple[str, ...] = ("compact", "masked")


def validate_local_observation(
    num_agent_neighbors: int | None = None,
    num_landmark_neighbors: int | None = None,
    radius: float | None = None,
    knn_mode: str = "compact",
) -> None:
    """Check the options as mpe2's ``validate_partial_observability`` does.

    Args:
        num_agent_neighbors: a positive integer or ``None``.
        num_landmark_neighbors: a positive integer or ``None``.
        radius: a positive finite number or ``None``.
        knn_mode: ``"compact"`` or ``"masked"``.

    Raises:
        ValueError: naming the first bad option and its value.

    Examples:
        >>> validate_local_observation(num_agent_neighbors=3, radius=0.5)
        >>> validate_local_observation(num_agent_neighbors=0)
        Traceback (most recent call last):
        ...
        ValueError: num_agent_neighbors must be a positive integer or None, got 0
    """
    for name, count in (
        ("num_agent_neighbors", num_agent_neighbors),
        ("num_landmark_neighbors", num_landmark_neighbors),
    ):
        if count is not None and not (
            isinstance(count, Integral) and not isinstance(count, bool) and count > 0
        ):
            raise ValueError(f"{name} must be a positive integer or None, got {count!r}")
    if radius is not None and not (
        isinstance(radius, Real)
        and not isinstance(radius, bool)
        and np.isfinite(radius)
        and radius > 0
    ):
        raise ValueError(f"radius must be a positive finite number or None, got {radius!r}")
    if knn_mode not in KNN_MODES:
        raise ValueError(f"knn_mode must be one of {KNN_MODES}, got {knn_mode!r}")


def pairwise_distances(agent_pos: np.ndarray, entity_pos: np.ndarray) -> np.ndarray:
    """Distance from every agent to every entity, ``[B, N, M]``, C-contiguous.

    The squares of the coordinates are added in order, as ``np.linalg.norm`` adds them
    in mpe2's ``nearest_entities``.
    :func:`nearest_first` reads rows of ``M`` distances; the batch-last layout of
    :class:`~torchrl_safe_marl.envs.world.World` would need a copy first.

    Args:
        agent_pos: ``[B, N, D]``.
        entity_pos: ``[B, M, D]``.

    Examples:
        >>> pairwise_distances(np.zeros((1, 1, 2)), np.array([[[3.0, 4.0], [1.0, 0.0]]]))
        array([[[5., 1.]]])
    """
    agent_pos, entity_pos = np.ascontiguousarray(agent_pos), np.ascontiguousarray(entity_pos)
    offsets = [
        entity_pos[:, None, :, d] - agent_pos[:, :, None, d] for d in range(agent_pos.shape[-1])
    ]
    return np.sqrt(squared_norm(offsets, like_einsum=False))


def without_self(square: np.ndarray) -> np.ndarray:
    """Drop the diagonal of agent-to-agent values: ``[B, N, N, *F]`` → ``[B, N, N−1, *F]``.

    Row ``i`` keeps the other agents in agent order (:func:`.base.other_agents`): the
    same as indexing with ``other_agents(N)``, by reshapes (one copy of the result)
    instead of a gather.

    Examples:
        >>> without_self(np.arange(9).reshape(1, 3, 3))
        array([[[1, 2],
                [3, 5],
                [6, 7]]])
    """
    num_envs, n_agents, _, *features = square.shape
    flat = square.reshape(num_envs, n_agents * n_agents, *features)[:, 1:]  # after (0, 0)
    # rows of N + 1 each begin just after a diagonal entry and end on the next one
    rows = flat.reshape(num_envs, n_agents - 1, n_agents + 1, *features)[:, :, :-1]
    return rows.reshape(num_envs, n_agents, n_agents - 1, *features)


ARGMIN_ROUNDS_MAX_K = 8  # up to this many neighbours, k argmin passes beat a full sort


def nearest_first(distance: np.ndarray, k: int) -> np.ndarray:
    """Indices of the ``min(k, M)`` nearest entities, nearest first, ``[..., min(k, M)]``.

    Equal distances keep entity order, the order of a stable sort (mpe2
    ``nearest_entities`` sorts with ``np.argsort``). A few neighbours are found by
    ``k`` passes of ``argmin`` (its first minimum is the lowest index), ``O(k·M)`` a
    row; more by a stable ``argsort``. The distances must be finite.

    Args:
        distance: ``[..., M]``.
        k: how many entities.

    Examples:
        >>> nearest_first(np.array([[0.4, 0.1, 0.3, 0.1]]), 3)
        array([[1, 3, 2]])
    """
    n_entities = distance.shape[-1]
    k = min(k, n_entities)
    if k > ARGMIN_ROUNDS_MAX_K or k == n_entities:
        return np.argsort(distance, axis=-1, kind="stable")[..., :k]
    remaining = np.array(distance, dtype=np.float64, order="C")  # [..., M], chosen → inf
    index = np.empty((*distance.shape[:-1], k), dtype=np.intp)
    for rank in range(k):  # k passes over every row at once
        nearest = remaining.argmin(axis=-1)[..., None]  # [..., 1]
        index[..., rank : rank + 1] = nearest
        np.put_along_axis(remaining, nearest, np.inf, axis=-1)
    return index


@dataclass
class Slots:
    """Which entity each observation slot of each agent holds.

    Args:
        index: entity in each slot (a column of the distances it was chosen from),
            ``[B, N, S]``; any entity in an empty slot.
        visible: whether the slot holds an observed entity, ``[B, N, S]``.
    """

    index: np.ndarray
    visible: np.ndarray

    @property
    def n_slots(self) -> int:
        """Number of slots ``S`` of each agent."""
        return self.index.shape[-1]

    def relabel(self, columns: np.ndarray) -> Slots:
        """The same slots with ``index`` mapped through each agent's ``columns[i]``.

        Args:
            columns: entity of each distance column for each agent, ``[N, M]`` (e.g.
                :func:`.base.other_agents`, the other agents of each agent).
        """
        n_agents = self.index.shape[1]
        if columns.shape[-1] == 0:
            return Slots(np.zeros_like(self.index), self.visible)
        index = columns[np.arange(n_agents)[None, :, None], self.index]  # [B, N, S]
        return Slots(index, self.visible)

    def gather(self, values: np.ndarray) -> np.ndarray:
        """Per-slot values ``[B, N, S, F]``, zeros in the empty slots.

        Args:
            values: ``[B, M, F]`` per entity (absolute positions, messages).
        """
        num_envs, n_agents = self.index.shape[:2]
        if values.shape[1] == 0:
            return np.zeros((num_envs, n_agents, self.n_slots, values.shape[-1]))
        slot_values = values[np.arange(num_envs)[:, None, None], self.index]  # [B, N, S, F]
        return np.where(self.visible[..., None], slot_values, 0.0)

    def offsets(self, entity_pos: np.ndarray, agent_pos: np.ndarray) -> np.ndarray:
        """``p_e − p_i`` of the entity in each slot, zeros in the empty slots, ``[B, N, S, D]``.

        Args:
            entity_pos: ``[B, M, D]``.
            agent_pos: ``[B, N, D]``.
        """
        num_envs, n_agents = self.index.shape[:2]
        if entity_pos.shape[1] == 0:
            return np.zeros((num_envs, n_agents, self.n_slots, entity_pos.shape[-1]))
        slot_pos = entity_pos[np.arange(num_envs)[:, None, None], self.index]  # [B, N, S, D]
        return np.where(self.visible[..., None], slot_pos - agent_pos[:, :, None, :], 0.0)


def observed_slots(
    distance: np.ndarray,
    num_neighbors: int | None,
    radius: float | None = None,
    knn_mode: str = "compact",
) -> Slots:
    """The slots of a local observation of one kind of entity (mpe2 ``observed_entity_slots``).

    Sorted by distance, the entities within the radius come first, so the
    ``num_neighbors`` nearest visible ones are the visible ones of the
    ``num_neighbors`` nearest.

    Args:
        distance: from each agent to each entity, ``[B, N, M]``, finite.
        num_neighbors: how many of the nearest visible entities are observed
            (``None``: all visible ones).
        radius: entities farther than this are hidden (``None``: none hidden).
        knn_mode: ``"compact"``: ``num_neighbors`` slots (``M`` with ``None``),
            nearest first; ``"masked"``: ``M`` slots in entity order.

    Examples:
        >>> distance = np.array([[[0.5, 0.1, 0.9, 0.3]]])  # [B=1, N=1, M=4]
        >>> slots = observed_slots(distance, 3, radius=0.4)
        >>> slots.index, slots.visible
        (array([[[1, 3, 0]]]), array([[[ True,  True, False]]]))
        >>> observed_slots(distance, 2, knn_mode="masked").visible
        array([[[False,  True, False,  True]]])
    """
    n_entities = distance.shape[-1]
    if knn_mode not in KNN_MODES:
        raise ValueError(f"knn_mode must be one of {KNN_MODES}, got {knn_mode!r}")
    in_radius = None if radius is None else distance <= radius  # [B, N, M]
    entity_order = np.broadcast_to(np.arange(n_entities), distance.shape)
    if num_neighbors is None and radius is None:  # every entity, in entity order
        return Slots(index=entity_order, visible=np.ones(distance.shape, dtype=bool))
    if knn_mode == "masked":
        if num_neighbors is None:
            return Slots(index=entity_order, visible=in_radius)
        visible = np.zeros(distance.shape, dtype=bool)
        np.put_along_axis(visible, nearest_first(distance, num_neighbors), True, axis=-1)
        if in_radius is not None:
            visible &= in_radius
        return Slots(index=entity_order, visible=visible)
    n_slots = n_entities if num_neighbors is None else num_neighbors
    index = nearest_first(distance, n_slots)  # [B, N, min(S, M)]
    if in_radius is None:
        visible = np.ones(index.shape, dtype=bool)
    else:
        visible = np.take_along_axis(in_radius, index, axis=-1)
    missing = n_slots - index.shape[-1]  # more slots than entities: empty ones
    if missing:
        pad = ((0, 0), (0, 0), (0, missing))
        index, visible = np.pad(index, pad), np.pad(visible, pad)
    return Slots(index=index, visible=visible)


@dataclass(frozen=True)
class LocalObservation:
    """The options of a local observation, mpe2 ``simple_spread_v4``'s names and meaning.

    Args:
        num_agent_neighbors: other agents observed, the nearest (``None``: all).
        num_landmark_neighbors: landmarks observed, the nearest (``None``: all); each
            scenario says which entities count as its landmarks.
        radius: only entities within this distance are observed (``None``: any).
        knn_mode: ``"compact"`` (nearest-first slots, zero padded) or ``"masked"``
            (the full observation's slots, zeros for the entities not observed).

    Raises:
        ValueError: for a bad option, naming it (:func:`validate_local_observation`).

    Examples:
        >>> options = LocalObservation(num_agent_neighbors=2)
        >>> distance = np.array([[[0.3, 0.2, 0.7], [0.1, 0.5, 0.4]]])  # [B=1, N=2, M=3]
        >>> options.agent_slots(distance).index
        array([[[1, 0],
                [0, 2]]])
        >>> LocalObservation().is_full
        True
    """

    num_agent_neighbors: int | None = None
    num_landmark_neighbors: int | None = None
    radius: float | None = None
    knn_mode: KNNMode = "compact"

    def __post_init__(self) -> None:
        validate_local_observation(
            self.num_agent_neighbors, self.num_landmark_neighbors, self.radius, self.knn_mode
        )

    @property
    def is_full(self) -> bool:
        """Whether every entity is observed in entity order (no count, no radius)."""
        return (
            self.num_agent_neighbors is None
            and self.num_landmark_neighbors is None
            and self.radius is None
        )

    def agent_slots(self, distance: np.ndarray) -> Slots:
        """Slots of the other agents, from their distances ``[B, N, N−1]``."""
        return observed_slots(distance, self.num_agent_neighbors, self.radius, self.knn_mode)

    def landmark_slots(self, distance: np.ndarray) -> Slots:
        """Slots of one kind of landmark, from their distances ``[B, N, L]``."""
        return observed_slots(distance, self.num_landmark_neighbors, self.radius, self.knn_mode)
