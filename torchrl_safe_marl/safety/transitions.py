"""The transitions the learned constraint model is fitted on (Dalal et al. 2018, step 1).

:func:`collect_transitions` rolls random actions out in the env, or those of a behaviour
policy (e.g. a scripted controller whose agents converge) mixed with random ones
(``policy``, ``random_fraction``, ``action_noise``), and stores every agent's transition
``(o, a, c, c′)``: random flights rarely bring agents close, and the transitions near a
collision are the ones the safety layer acts on.

The transitions are a flat TensorDict ``[S]`` with ``observation`` ``[S, O]``, ``action``
``[S, A]``, ``constraint`` and ``next_constraint`` ``[S, K]``; when the env writes
partners, also ``partner_action`` ``[S, K, A]`` (zero where none), ``has_partner``
``[S, K]`` and ``valid`` ``[S, K]``, false where the step changed the partner of
constraint ``k`` (constraints sorted nearest first then compare different pairs), and if
asked ``partner_observation`` ``[S, K, O]`` (zero where none); when it writes its
jacobian, ``jacobian`` ``[S, K, A]``, and its force jacobian, ``force_jacobian``
``[S, K, D]``.

With ``hold = H > 1`` every action (random or the behaviour's) is held for ``H`` agent
steps and a transition spans them: ``(o_t, a_t, c_t, c_{t+H})`` with
``a_t = a_{t+1} = … = a_{t+H−1}``, the windows starting at ``t = 0, H, 2H, …`` of each
rollout (a window that holds a reset is dropped, and ``valid`` compares the partners
at ``t`` and ``t + H``). The model fitted on them predicts the change of the
constraints while the command is held, ``c(s_{t+H}) ≈ c(s_t) + g(o_t)ᵀa_t``: for an
actuator that answers a command late (a quadrotor's velocity loop) the effect the
safety layer relies on, where one step's change is mostly that of the commands before.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase

__all__ = ["collect_transitions"]


class _Held(TensorDictModuleBase):
    """Each action of ``behaviour`` (``None``: uniformly random ones of the env's spec)
    held for ``hold`` calls: the behaviour runs at calls ``0, hold, 2·hold, …`` since
    the last :meth:`restart`, and the calls between repeat its action."""

    def __init__(
        self,
        behaviour: TensorDictModuleBase | None,
        env: EnvBase,
        action_key: NestedKey,
        hold: int,
    ) -> None:
        super().__init__()
        self.behaviour = behaviour
        self.spec = env.full_action_spec[action_key]
        self.action_key = action_key
        self.hold = hold
        self.in_keys = list(behaviour.in_keys) if behaviour is not None else []
        self.out_keys = [action_key]
        self.restart()

    def restart(self) -> None:
        """The next call runs the behaviour (a new rollout begins)."""
        self._calls = 0
        self._action: torch.Tensor | None = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._calls % self.hold == 0:  # restart() sets the calls to 0
            if self.behaviour is None:
                self._action = self.spec.rand()
            else:
                self._action = self.behaviour(tensordict).get(self.action_key)
        self._calls += 1
        tensordict.set(self.action_key, self._action.clone())
        return tensordict


class _MixedBehaviour(TensorDictModuleBase):
    """A policy's actions, noised and in part replaced by uniformly random ones.

    Each agent-step takes ``clip(π(o) + ε, low, high)``, ``ε ~ N(0, action_noise²)``,
    or with probability ``random_fraction`` a uniform action of the env's spec.
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        env: EnvBase,
        action_key: NestedKey,
        random_fraction: float,
        action_noise: float,
    ) -> None:
        super().__init__()
        self.policy = policy
        self.spec = env.full_action_spec[action_key]
        self.action_key = action_key
        self.random_fraction = random_fraction
        self.action_noise = action_noise
        self.in_keys = list(policy.in_keys)
        self.out_keys = [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.policy(tensordict)
        action = tensordict.get(self.action_key)  # [B, N, A]
        if self.action_noise > 0:
            action = action + self.action_noise * torch.randn_like(action)
        low, high = self.spec.space.low.to(action), self.spec.space.high.to(action)
        action = torch.maximum(torch.minimum(action, high), low)
        if self.random_fraction > 0:
            random_action = self.spec.rand().to(action)  # [B, N, A]
            replace = torch.rand(action.shape[:-1], device=action.device) < self.random_fraction
            action = torch.where(replace.unsqueeze(-1), random_action, action)
        tensordict.set(self.action_key, action)
        return tensordict


def collect_transitions(
    env: EnvBase,
    num_episodes: int,
    *,
    group: str = "agents",
    steps_per_episode: int = 25,
    seed: int | None = None,
    policy: TensorDictModuleBase | None = None,
    random_fraction: float = 0.0,
    action_noise: float = 0.0,
    partner_observation: bool = False,
    hold: int = 1,
    observation_key: NestedKey | None = None,
    action_key: NestedKey | None = None,
    constraint_key: NestedKey | None = None,
    partner_key: NestedKey | None = None,
    jacobian_key: NestedKey | None = None,
    force_jacobian_key: NestedKey | None = None,
) -> TensorDict:
    """Roll out random (or behaviour) actions and flatten every agent-step (Dalal step 1).

    ``ceil(num_episodes / env.batch_size.numel())`` rollouts of ``steps_per_episode``
    steps are run with the env's ``rand_action``, or with ``policy`` (resets happen
    inside the rollouts); a transition is kept whatever its ``done`` flag, since
    ``("next", ...)`` holds the state reached by the step.

    Args:
        env: a TorchRL env writing the observation and the constraint values.
        num_episodes: number of episodes to sample (over all batched worlds).

    Keyword Args:
        group: the agents' group.
        steps_per_episode: rollout length.
        seed: seed of the env and of the random actions (the global torch RNG is kept).
        policy: a TensorDict module writing the action, the behaviour whose states
            are sampled instead of random actions' (e.g. a scripted controller,
            whose agents meet); ``None``: uniformly random actions.
        random_fraction: with ``policy``, the probability with which each agent-step
            takes a uniformly random action instead of the policy's, so that the
            data also shows the actions the policy does not take.
        action_noise: with ``policy``, the standard deviation of a Gaussian noise
            added to its actions (then clipped to the action box).
        partner_observation: also keep the observation of each constraint's partner
            (``K`` observations a transition: memory).
        hold: ``H``, the agent steps each action is held and each transition spans,
            ``(o_t, a_t, c_t, c_{t+H})`` (module docstring); 1, the default, is one step
            of a new action each step (Dalal et al.'s transitions).
        observation_key, action_key, constraint_key, partner_key, jacobian_key,
        force_jacobian_key: the keys, by default ``(group, "observation")``,
            ``(group, "action")``, ``(group, "constraint")``,
            ``(group, "constraint_partner")``, ``(group, "constraint_jacobian")`` and
            ``(group, "constraint_force_jacobian")``.

    Returns:
        a flat TensorDict ``[S]`` of the fields the module docstring lists.

    Examples:
        >>> from torchrl_safe_marl.envs import ParticleEnv
        >>> from torchrl_safe_marl.envs.scripted import TargetSeekingUAVController
        >>> env = ParticleEnv("uav", num_envs=4, n_agents=3, seed=0)
        >>> data = collect_transitions(
        ...     env, 4, policy=TargetSeekingUAVController(), random_fraction=0.2, seed=0
        ... )
        >>> data["force_jacobian"].shape[1:]
        torch.Size([3, 3])
    """
    _check_behaviour(policy, random_fraction, action_noise)
    _check_hold(hold, steps_per_episode)
    action_key = action_key or (group, "action")
    if policy is not None:
        policy = _MixedBehaviour(policy, env, action_key, random_fraction, action_noise)
    if hold > 1:
        policy = _Held(policy, env, action_key, hold)
    data = _rollout_steps(env, num_episodes, steps_per_episode, seed, policy, hold)  # [R·B·W]
    out = _flat_fields(
        data,
        observation_key or (group, "observation"),
        action_key,
        constraint_key or (group, "constraint"),
        partner_key or (group, "constraint_partner"),
        {
            "jacobian": jacobian_key or (group, "constraint_jacobian"),
            "force_jacobian": force_jacobian_key or (group, "constraint_force_jacobian"),
        },
        partner_observation,
    )
    return TensorDict(out, batch_size=[out["action"].shape[0]])


def _flat_fields(
    data: TensorDictBase,
    observation_key: NestedKey,
    action_key: NestedKey,
    constraint_key: NestedKey,
    partner_key: NestedKey,
    jacobian_keys: dict[str, NestedKey],
    partner_observation: bool,
) -> dict[str, torch.Tensor]:
    """The fields of the transitions (module docstring), one row an agent-step, from the
    rollouts' steps ``data`` ``[S']``."""
    observation = data.get(observation_key)  # [S', N, O]
    action = data.get(action_key)  # [S', N, A]
    constraint = data.get(constraint_key)  # [S', N, K]
    next_constraint = data.get(("next", *_as_tuple(constraint_key)))
    out = {
        "observation": observation.reshape(-1, observation.shape[-1]),
        "action": action.reshape(-1, action.shape[-1]),
        "constraint": constraint.reshape(-1, constraint.shape[-1]),
        "next_constraint": next_constraint.reshape(-1, constraint.shape[-1]),
    }
    for name, key in jacobian_keys.items():
        jacobian = data.get(key, None)
        if jacobian is not None:
            out[name] = jacobian.reshape(-1, *jacobian.shape[-2:])
    partner = data.get(partner_key, None)
    if partner is not None:
        # c′_k must be the same constraint's next value: the pair may change (nearest first)
        next_partner = data.get(("next", *_as_tuple(partner_key)))
        out["valid"] = (next_partner == partner).reshape(-1, constraint.shape[-1])
        out.update(_partner_fields(partner, observation, action, partner_observation))
    elif partner_observation:
        raise ValueError("partner_observation needs an env that writes constraint partners")
    return out


def _check_behaviour(
    policy: TensorDictModuleBase | None, random_fraction: float, action_noise: float
) -> None:
    """The behaviour arguments of :func:`collect_transitions`: a ``ValueError`` if wrong."""
    if not 0.0 <= random_fraction <= 1.0:
        raise ValueError(f"random_fraction must lie in [0, 1], got {random_fraction}")
    if action_noise < 0:
        raise ValueError(f"action_noise must be non-negative, got {action_noise}")
    if policy is None and (random_fraction > 0 or action_noise > 0):
        raise ValueError(
            "random_fraction and action_noise mix a behaviour policy's actions: give a policy "
            "(without one every action is random)"
        )


def _check_hold(hold: int, steps_per_episode: int) -> None:
    """A ``ValueError`` for a ``hold`` that is not a positive integer or that is longer
    than a rollout (no window would fit)."""
    if isinstance(hold, bool) or int(hold) != hold or hold < 1:
        raise ValueError(f"hold must be a positive integer (agent steps), got {hold!r}")
    if hold > steps_per_episode:
        raise ValueError(
            f"hold={hold} is longer than a rollout (steps_per_episode={steps_per_episode})"
        )


def _rollout_steps(
    env: EnvBase,
    num_episodes: int,
    steps_per_episode: int,
    seed: int | None,
    policy: TensorDictModuleBase | None,
    hold: int = 1,
) -> TensorDictBase:
    """Enough rollouts for ``num_episodes``, every step (or with ``hold`` every window of
    :func:`_windows`) flat, ``[R·B·W]``; the global torch RNG is left as it was."""
    num_rollouts = max(1, math.ceil(num_episodes / max(1, env.batch_size.numel())))
    rollouts = []
    with torch.random.fork_rng():
        if seed is not None:
            torch.manual_seed(seed)
            env.set_seed(seed)
        with torch.no_grad():
            for _ in range(num_rollouts):
                if isinstance(policy, _Held):
                    policy.restart()
                rollout = env.rollout(steps_per_episode, policy, break_when_any_done=False)
                rollouts.append(rollout if hold == 1 else _windows(rollout, hold))
    return torch.cat([r.reshape(-1) for r in rollouts])


def _windows(rollout: TensorDictBase, hold: int) -> TensorDictBase:
    """The windows of ``hold`` steps of a rollout ``[*B, T]``, flat ``[S']``: each the
    step at its start ``t`` with ``"next"`` the state after its last step ``t + hold − 1``;
    windows with a reset inside (a ``done`` before their last step) are dropped."""
    steps = rollout.shape[-1]
    starts = torch.arange(0, steps - hold + 1, hold)  # [W]
    first = rollout[..., starts].clone()
    first.set("next", rollout[..., starts + hold - 1].get("next").clone())
    done = rollout.get(("next", "done"), None)
    if done is None:
        return first.reshape(-1)
    done = done.reshape(*rollout.shape, -1).any(-1)  # [*B, T]
    windows = starts.numel()
    # a done at any step of a window but its last: [*B, W, hold] → [*B, W]
    inside = done[..., : windows * hold].unflatten(-1, (windows, hold))[..., :-1].any(-1)
    return first.reshape(-1)[~inside.reshape(-1)]


def _of_partners(values: torch.Tensor, partner: torch.Tensor) -> torch.Tensor:
    """Each constraint's partner's ``values`` ``[S', N, K, F]`` (zero where none), from
    the agents' ``values`` ``[S', N, F]`` and the partner indices ``[S', N, K]``."""
    size = values.shape[-1]
    index = partner.clamp_min(0).flatten(-2).unsqueeze(-1).expand(-1, -1, size)
    of_partners = values.gather(-2, index).view(*partner.shape, size)
    return of_partners * (partner >= 0).unsqueeze(-1)


def _partner_fields(
    partner: torch.Tensor,
    observation: torch.Tensor,
    action: torch.Tensor,
    partner_observation: bool,
) -> dict[str, torch.Tensor]:
    """The flat ``partner_action`` ``[S, K, A]``, ``has_partner`` ``[S, K]`` and, if asked,
    ``partner_observation`` ``[S, K, O]`` of :func:`collect_transitions`."""
    n_constraints = partner.shape[-1]
    fields = {
        "partner_action": _of_partners(action, partner).reshape(
            -1, n_constraints, action.shape[-1]
        ),
        "has_partner": (partner >= 0).reshape(-1, n_constraints),
    }
    if partner_observation:
        fields["partner_observation"] = _of_partners(observation, partner).reshape(
            -1, n_constraints, observation.shape[-1]
        )
    return fields


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)
