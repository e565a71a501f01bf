r"""The multi-agent critic :math:`Q_i` (centralized, independent or k-nearest-neighbour).

All critics share one tensordict interface, which is what
:class:`~torchrl_safe_marl.objectives.MADDPGLoss` relies on:

- ``in_keys``: ``[(group, "observation"), (group, "action")]``, plus
  ``(group, "position")`` for the k-nearest-neighbour critic; tensors of shape
  ``[*, N, O]``, ``[*, N, A]``, ``[*, N, D]``.
- ``out_keys``: ``[(group, "state_action_value")]`` of shape ``[*, N, 1]``:
  row ``i`` is :math:`Q_i`.
- ``*`` may be any number of leading dims. An action with more leading dims
  than the observation, ``[*, S, N, A]`` against ``[*, N, O]``, is read as
  ``S`` joint actions for the same observations (the observation is broadcast);
  this is how a loss evaluates several substituted joint actions in one call.
- optional input ``own_action_key`` (default ``(group, "own_action")``), not
  listed in ``in_keys``: when present, :math:`Q_i` is evaluated with agent
  ``i``'s own action read from it and every other agent's action read from
  ``(group, "action")``,

  .. math::
      Q_i(x, a_1, \ldots, a_{i-1}, \tilde a_i, a_{i+1}, \ldots, a_N),

  the quantity of the MADDPG policy gradient (Lowe et al. 2017, eq. 6) with
  :math:`\tilde a_i = \mu_i(o_i)`. Each critic evaluates it on ``N`` rows, one
  per agent, where the generic form (``N`` substituted joint actions, each
  evaluated for every agent) takes ``N x N``.
- optional input ``neighbour_index_key`` of the k-nearest-neighbour critic
  (default ``(group, "neighbour_index")``), not listed in ``in_keys``: the indices
  ``[*, N, k]`` of each agent's ``k`` nearest agents, as
  :meth:`KNNCritic.find_neighbours` returns them for the same tensordict. When
  present the critic uses them instead of searching the positions itself, so that
  a loss evaluating the critic several times on the same states (the online value,
  the actor loss) searches once per state. A critic with a ``find_neighbours``
  method declares this input by its ``neighbour_index_key`` attribute.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP

from torchrl_safe_marl.modules.agent_mlp import AgentMLP

__all__ = [
    "CentralizedCritic",
    "IndependentCritic",
    "KNNCritic",
    "make_critic",
    "CRITIC_KINDS",
]


# The most offsets ``[*, C, N, D]`` of one chunk of the neighbour search.
_SEARCH_CHUNK_ELEMENTS = 1 << 25


def _num_cells(num_cells: int | Sequence[int]) -> list[int]:
    if isinstance(num_cells, int):
        return [num_cells, num_cells]
    return list(num_cells)


def _align_leading(tensor: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Broadcasts ``tensor`` ``[*, N, F]`` to the leading dims of ``like`` ``[*, S, N, F']``.

    Missing dims are inserted just before the agent dim, so that an observation
    ``[*, N, O]`` is shared by all ``S`` joint actions ``[*, S, N, A]``.
    """
    extra = like.ndim - tensor.ndim
    if extra > 0:
        tensor = tensor.reshape(*tensor.shape[:-2], *((1,) * extra), *tensor.shape[-2:])
    return tensor.expand(*like.shape[:-1], tensor.shape[-1])


class _MultiAgentCritic(TensorDictModuleBase):
    """Reads observations, actions (and an optional own action), writes :math:`Q_i` per agent.

    The constructor that every critic shares: the keys under ``group`` and the
    network ``net`` with :meth:`_in_features` inputs per agent (:meth:`_make_net`).
    A subclass sets what differs (the input size, extra input keys, the network)
    by those hooks, so that the arguments, their defaults and the parameter names
    of the checkpoints are written once. Arguments: as in :class:`CentralizedCritic`.
    """

    sees_other_groups = False  # whether the critic reads other groups (context_groups)

    def __init__(
        self,
        n_agent_inputs: int,
        n_agent_actions: int,
        n_agents: int,
        *,
        group: str = "agents",
        share_params: bool = False,
        num_cells: int | Sequence[int] = (64, 64),
        activation_class: type[nn.Module] = nn.ReLU,
        observation_key: str = "observation",
        action_key: str = "action",
        own_action_key: str = "own_action",
        value_key: str = "state_action_value",
        device: torch.device | str | None = None,
        context_groups: dict[str, tuple[int, int, int]] | None = None,
    ) -> None:
        super().__init__()
        if context_groups and not self.sees_other_groups:
            raise ValueError(
                f"{type(self).__name__} does not see other groups; context_groups "
                f"{list(context_groups)} is for the centralized critic"
            )
        self.context_groups = dict(context_groups or {})
        self.n_agents = n_agents
        self.observation_key = (group, observation_key)
        self.action_key = (group, action_key)
        self.own_action_key = (group, own_action_key)
        self.value_key = (group, value_key)
        self.in_keys = [self.observation_key, self.action_key, *self._extra_in_keys()]
        self.out_keys = [self.value_key]
        self.net = self._make_net(
            self._in_features(n_agent_inputs + n_agent_actions),
            n_agents,
            share_params=share_params,
            num_cells=_num_cells(num_cells),
            activation_class=activation_class,
            device=device,
        )

    def _in_features(self, pair_features: int) -> int:
        """Input size of one agent's critic, from the size ``O + A`` of one agent's pair."""
        raise NotImplementedError

    def _extra_in_keys(self) -> list[NestedKey]:
        """Inputs read beyond the observation and the action."""
        return []

    def _make_net(
        self,
        in_features: int,
        n_agents: int,
        *,
        share_params: bool,
        num_cells: list[int],
        activation_class: type[nn.Module],
        device: torch.device | str | None,
    ) -> nn.Module:
        """The network ``[*, N, in_features] → [*, N, 1]``: an :class:`AgentMLP`."""
        return AgentMLP(
            in_features,
            1,
            n_agents,
            share_params=share_params,
            num_cells=num_cells,
            activation_class=activation_class,
            device=device,
        )

    def _read(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, ...]:
        action = tensordict.get(self.action_key)
        own_action = tensordict.get(self.own_action_key, None)
        if own_action is not None and own_action.ndim > action.ndim:
            action = _align_leading(action, own_action)
        elif own_action is not None:
            own_action = _align_leading(own_action, action)
        observation = _align_leading(tensordict.get(self.observation_key), action)
        return observation, action, own_action

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation, action, own_action = self._read(tensordict)
        value = self._value(tensordict, observation, action, own_action)
        tensordict.set(self.value_key, value)
        return tensordict

    def _value(
        self,
        tensordict: TensorDictBase,
        observation: torch.Tensor,
        action: torch.Tensor,
        own_action: torch.Tensor | None,
    ) -> torch.Tensor:
        raise NotImplementedError


class CentralizedCritic(_MultiAgentCritic):
    r"""The MADDPG critic: :math:`Q_i(x, a_1, \ldots, a_N)` with :math:`x = (o_1, \ldots, o_N)`.

    Agent ``i``'s critic is an MLP on the concatenation of every agent's
    observation and action (Lowe et al. 2017, §4.1), ordered ego-first:
    ``(o_i, a_i)`` and then the other agents' pairs in index order. It has the
    parameters of ``MultiAgentMLP(centralized=True)``; it is evaluated as an
    :class:`~torchrl_safe_marl.modules.AgentMLP` on an input whose row ``i`` is the joint
    vector seen by :math:`Q_i`, which lets row ``i`` carry agent ``i``'s own
    action from ``own_action_key`` (see the module docstring) at no extra cost.
    With separate parameters the ordering is only a fixed relabelling of each
    critic's inputs; with ``share_params=True`` it is what lets one network serve
    every agent of a homogeneous team, each seeing the world from its own seat.

    With several groups of agents (speaker and listener, adversaries and good agents)
    the critic of one group sees every group (Lowe et al.: :math:`x` holds all
    observations, :math:`a` all actions): ``context_groups`` names the other groups and
    their sizes, and their observations and actions, flattened in the order given, are
    appended to every row.

    Args:
        n_agent_inputs (int): observation size ``O`` of one agent.
        n_agent_actions (int): action size ``A`` of one agent.
        n_agents (int): number of agents ``N``; the input size is ``N (O + A)``.

    Keyword Args:
        group (str): the agent group of the keys. Defaults to ``"agents"``.
        share_params (bool): one critic for all agents, fed ego-first inputs
            (for homogeneous agents). Defaults to ``False``.
        num_cells (int or sequence of int): hidden sizes. Defaults to ``(64, 64)``.
        activation_class (type): hidden activation. Defaults to :class:`~torch.nn.ReLU`.
        observation_key, action_key, own_action_key, value_key (str): leaf names of
            the keys under ``group``. Default to ``"observation"``, ``"action"``,
            ``"own_action"`` and ``"state_action_value"``.
        device (torch.device, optional): where to build the parameters.
        context_groups (dict, optional): the other groups the critic sees, group →
            ``(n_agents, observation size, action size)``; read under the same leaf
            names as this group's. Defaults to none.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> critic = CentralizedCritic(18, 5, n_agents=3)
        >>> td = TensorDict(
        ...     {"agents": {"observation": torch.randn(4, 3, 18), "action": torch.rand(4, 3, 5)}},
        ...     batch_size=[4],
        ... )
        >>> critic(td)["agents", "state_action_value"].shape
        torch.Size([4, 3, 1])
    """

    sees_other_groups = True

    def _in_features(self, pair_features: int) -> int:
        context = sum(n * (obs + act) for n, obs, act in self.context_groups.values())
        return self.n_agents * pair_features + context  # every agent's (o_j, a_j)

    def _extra_in_keys(self) -> list[NestedKey]:
        leaves = (self.observation_key[-1], self.action_key[-1])
        return [(group, leaf) for group in self.context_groups for leaf in leaves]

    def _context(self, tensordict: TensorDictBase, rows: torch.Tensor) -> torch.Tensor | None:
        """The other groups' observations and actions, flattened, for every row ``[*, N, F]``."""
        if not self.context_groups:
            return None
        parts = [tensordict.get(key).flatten(-2) for key in self._extra_in_keys()]
        context = torch.cat(parts, -1).unsqueeze(-2)  # [*, 1, F]
        extra = rows.ndim - context.ndim
        if extra > 0:  # rows of several joint actions [*, S, N, R]
            context = context.reshape(*context.shape[:-2], *((1,) * extra), *context.shape[-2:])
        return context.expand(*rows.shape[:-1], context.shape[-1])

    @functools.cached_property
    def ego_order(self) -> torch.Tensor:
        """Ego-first input order ``[N, N]``: row ``i`` lists ``i``, then the others in index order."""
        n_agents = self.n_agents
        return torch.tensor([[i, *(j for j in range(n_agents) if j != i)] for i in range(n_agents)])

    def _value(self, tensordict, observation, action, own_action):
        order = self.ego_order.to(action.device)  # [N, N]: row i lists i first, then the others
        pairs = torch.cat([observation, action], -1)  # [*, N, O + A]
        rows = pairs[..., order, :].flatten(-2)  # [*, N, N (O + A)]
        if own_action is not None:
            # ego-first: agent i's own action is in slot 0 of row i, right after o_i
            n_obs = observation.shape[-1]
            rows = torch.cat(
                [rows[..., :n_obs], own_action, rows[..., n_obs + own_action.shape[-1] :]], -1
            )
        context = self._context(tensordict, rows)
        if context is not None:
            rows = torch.cat([rows, context], -1)
        return self.net(rows)  # [*, N, 1]


class IndependentCritic(_MultiAgentCritic):
    r"""The DDPG baseline: :math:`Q_i(o_i, a_i)` from agent ``i``'s own observation and action.

    Args:
        n_agent_inputs (int): observation size ``O`` of one agent.
        n_agent_actions (int): action size ``A`` of one agent.
        n_agents (int): number of agents ``N``.

    Keyword Args:
        group, share_params, num_cells, activation_class, observation_key,
        action_key, own_action_key, value_key, device: as in :class:`CentralizedCritic`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> critic = IndependentCritic(18, 5, n_agents=3)
        >>> td = TensorDict(
        ...     {"agents": {"observation": torch.randn(4, 3, 18), "action": torch.rand(4, 3, 5)}},
        ...     batch_size=[4],
        ... )
        >>> critic(td)["agents", "state_action_value"].shape
        torch.Size([4, 3, 1])
    """

    def _in_features(self, pair_features: int) -> int:
        return pair_features  # (o_i, a_i)

    def _value(self, tensordict, observation, action, own_action):
        if own_action is not None:
            action = own_action
        return self.net(torch.cat([observation, action], -1))  # [*, N, 1]


class KNNCritic(_MultiAgentCritic):
    r"""A critic that sees agent ``i`` and its ``k`` nearest agents (seed 003, §3.4).

    .. math::
        Q_i\big(o_i, a_i, o_{j_1}, a_{j_1}, \ldots, o_{j_k}, a_{j_k}\big), \qquad
        \|p_i - p_{j_1}\| \le \ldots \le \|p_i - p_{j_k}\|,

    where :math:`j_1, \ldots, j_k \neq i` are the ``k`` agents nearest to agent ``i``
    by position :math:`p`, in order of distance. The input size ``(k + 1)(O + A)``
    does not depend on ``N``; with ``share_params=True`` (the default) neither does
    the parameter count, and the same critic can be evaluated for any ``N > k``.
    Neighbours are found with :func:`torch.topk` on the pairwise distances, for as
    many agents at once as a bounded chunk of memory holds, and their observations
    and actions are gathered in one batched call that reads only the ``N k``
    neighbour rows (no ``N x N`` tensor, forward or backward). A caller that
    evaluates the critic several times on the same states finds them once with
    :meth:`find_neighbours` and passes them under ``neighbour_index_key``; without
    that entry the critic searches on every call.

    Args:
        n_agent_inputs (int): observation size ``O`` of one agent.
        n_agent_actions (int): action size ``A`` of one agent.
        n_agents (int): number of agents ``N``.
        k (int): number of neighbours, ``1 <= k < N``.

    Keyword Args:
        group (str): the agent group of the keys. Defaults to ``"agents"``.
        share_params (bool): one critic for all agents. Defaults to ``True``.
        num_cells (int or sequence of int): hidden sizes. Defaults to ``(64, 64)``.
        activation_class (type): hidden activation. Defaults to :class:`~torch.nn.ReLU`.
        position_key (str): leaf name of the positions ``[*, N, D]``. Defaults to ``"position"``.
        position_slice (tuple of int, optional): read the positions from
            ``observation[..., start:stop]`` instead of ``position_key``, e.g.
            ``(2, 4)`` for the MPE observation (self velocity, then self position).
            Defaults to ``None``.
        neighbour_index_key (str): leaf name of the optional input ``[*, N, k]``
            (long) holding each agent's neighbours as :meth:`find_neighbours`
            returns them, read instead of searching when present (not in
            ``in_keys``). Defaults to ``"neighbour_index"``.
        observation_key, action_key, own_action_key, value_key, device: as in
            :class:`CentralizedCritic`.

    Raises:
        ValueError: if ``k < 1`` or ``k >= n_agents``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> critic = KNNCritic(6, 2, n_agents=50, k=3)
        >>> td = TensorDict(
        ...     {
        ...         "agents": {
        ...             "observation": torch.randn(4, 50, 6),
        ...             "action": torch.rand(4, 50, 2),
        ...             "position": torch.randn(4, 50, 2),
        ...         }
        ...     },
        ...     batch_size=[4],
        ... )
        >>> critic(td)["agents", "state_action_value"].shape
        torch.Size([4, 50, 1])

        The neighbours found once and passed to the critic give the same values:

        >>> index = critic.find_neighbours(td)  # [4, 50, 3]
        >>> value = td["agents", "state_action_value"].clone()
        >>> td[critic.neighbour_index_key] = index
        >>> torch.equal(critic(td)["agents", "state_action_value"], value)
        True
    """

    def __init__(
        self,
        n_agent_inputs: int,
        n_agent_actions: int,
        n_agents: int,
        k: int,
        *,
        group: str = "agents",
        share_params: bool = True,
        num_cells: int | Sequence[int] = (64, 64),
        activation_class: type[nn.Module] = nn.ReLU,
        position_key: str = "position",
        position_slice: tuple[int, int] | None = None,
        neighbour_index_key: str = "neighbour_index",
        observation_key: str = "observation",
        action_key: str = "action",
        own_action_key: str = "own_action",
        value_key: str = "state_action_value",
        device: torch.device | str | None = None,
    ) -> None:
        self._check_k(k, n_agents)
        self.k = k
        self.share_params = share_params
        self.position_slice = position_slice
        self.position_key = None if position_slice is not None else (group, position_key)
        self.neighbour_index_key = (group, neighbour_index_key)
        super().__init__(
            n_agent_inputs,
            n_agent_actions,
            n_agents,
            group=group,
            share_params=share_params,
            num_cells=num_cells,
            activation_class=activation_class,
            observation_key=observation_key,
            action_key=action_key,
            own_action_key=own_action_key,
            value_key=value_key,
            device=device,
        )

    def _in_features(self, pair_features: int) -> int:
        return (self.k + 1) * pair_features  # agent i's pair, then its k neighbours'

    def _extra_in_keys(self) -> list[NestedKey]:
        return [] if self.position_key is None else [self.position_key]

    def _make_net(self, in_features: int, n_agents: int, *, share_params: bool, **options):
        if share_params:  # one MLP, whatever N
            return MLP(in_features=in_features, out_features=1, **options)
        return super()._make_net(in_features, n_agents, share_params=False, **options)

    @staticmethod
    def _check_k(k: int, n_agents: int) -> None:
        if not 1 <= k < n_agents:
            raise ValueError(
                f"KNNCritic needs 1 <= k < n_agents neighbours, got k={k} with n_agents={n_agents}."
            )

    def neighbours(self, position: torch.Tensor) -> torch.Tensor:
        """Indices of each agent's ``k`` nearest other agents, nearest first: the search.

        The squared distances ``[*, C, N]`` of a chunk of ``C`` agents are searched at
        a time, ``C`` as large as a fixed number of offsets allows (all agents of a
        small team at once); the index is the same for any chunking. It is computed
        without autograd: an index has no gradient.

        Args:
            position (torch.Tensor): positions of shape ``[*, N, D]``.

        Returns:
            a long tensor of shape ``[*, N, k]``.
        """
        n_agents = position.shape[-2]
        self._check_k(self.k, n_agents)
        # the offsets of one searching agent to all others, [*, N, D]
        offsets_per_agent = max(1, position.numel())
        chunk = max(1, _SEARCH_CHUNK_ELEMENTS // offsets_per_agent)  # searching agents a chunk
        with torch.no_grad():  # an index has no gradient: keep no [*, N, N, D] for backward
            parts = [
                self._nearest(position[..., start : start + chunk, :], position, start)
                for start in range(0, n_agents, chunk)
            ]
        return parts[0] if len(parts) == 1 else torch.cat(parts, -2)

    def _nearest(self, query: torch.Tensor, position: torch.Tensor, start: int) -> torch.Tensor:
        """:meth:`neighbours` of the agents ``start ... start + C - 1``, ``query`` ``[*, C, D]``."""
        offsets = query.unsqueeze(-2) - position.unsqueeze(-3)  # [*, C, N, D]
        distance = offsets.pow(2).sum(-1)  # [*, C, N], squared: same order
        agent = torch.arange(position.shape[-2], device=position.device)  # [N]
        self_mask = agent[start : start + query.shape[-2]].unsqueeze(-1) == agent  # [C, N]
        distance = distance.masked_fill(self_mask, float("inf"))
        return distance.topk(self.k, dim=-1, largest=False, sorted=True).indices  # [*, C, k]

    def find_neighbours(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The neighbours of the positions of ``tensordict``, to pass under ``neighbour_index_key``.

        Args:
            tensordict (TensorDictBase): holds the positions at ``position_key``
                (or the observation, with ``position_slice``), ``[*, N, D]``.

        Returns:
            a long tensor ``[*, N, k]``, as :meth:`neighbours`.
        """
        if self.position_slice is not None:
            start, stop = self.position_slice
            position = tensordict.get(self.observation_key)[..., start:stop]
        else:
            position = tensordict.get(self.position_key)
        return self.neighbours(position)

    def _value(self, tensordict, observation, action, own_action):
        index = tensordict.get(self.neighbour_index_key, None)
        if index is None:
            index = self.find_neighbours(tensordict)  # [*, N, k] on the positions' leading dims
        index = _align_leading(index, action)  # [*, S, N, k]: shared like the observation
        features = torch.cat([observation, action], -1)  # [*, N, F]
        n_features = features.shape[-1]
        # rows i k ... i k + k - 1 of the flat index are agent i's neighbours; gathering
        # them along the agent dim makes no [*, N, N, F] pool, nor its dense gradient
        flat_index = index.flatten(-2)  # [*, N k]
        neighbour_features = features.gather(
            -2, flat_index.unsqueeze(-1).expand(*flat_index.shape, n_features)
        )  # [*, N k, F]
        neighbour_features = neighbour_features.view(*index.shape, n_features)  # [*, N, k, F]
        if own_action is not None:
            own_features = torch.cat([observation, own_action], -1)
        else:
            own_features = features
        inputs = torch.cat([own_features, neighbour_features.flatten(-2)], -1)  # [*, N, (k+1) F]
        return self.net(inputs)  # [*, N, 1]


CRITIC_KINDS = {
    "centralized": CentralizedCritic,
    "independent": IndependentCritic,
    "knn": KNNCritic,
}


def make_critic(
    kind: str,
    n_agent_inputs: int,
    n_agent_actions: int,
    n_agents: int,
    **kwargs,
) -> TensorDictModuleBase:
    """Builds a critic by name.

    Args:
        kind (str): ``"centralized"`` (MADDPG), ``"independent"`` (DDPG) or
            ``"knn"`` (k nearest neighbours; needs ``k=``).
        n_agent_inputs (int): observation size ``O`` of one agent.
        n_agent_actions (int): action size ``A`` of one agent.
        n_agents (int): number of agents ``N``.
        **kwargs: keyword arguments of the critic class.

    Raises:
        ValueError: for an unknown ``kind``.

    Examples:
        >>> critic = make_critic("knn", 6, 2, n_agents=10, k=3)
        >>> critic.in_keys
        [('agents', 'observation'), ('agents', 'action'), ('agents', 'position')]
    """
    if kind not in CRITIC_KINDS:
        raise ValueError(f"Unknown critic kind {kind!r}; known kinds are {sorted(CRITIC_KINDS)}.")
    return CRITIC_KINDS[kind](n_agent_inputs, n_agent_actions, n_agents, **kwargs)
