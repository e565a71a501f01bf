"""Episode metrics from collected batches and evaluation rollouts.

The env carries ``EpisodeSum`` totals (see :func:`~.builders.build_env`) and a
``StepCounter``; at each step where an episode ends they hold that episode's sums.
The reported measures follow seed 003: **episode reward** is the reward summed over
agents and steps; **distance** is the scenario's per-step distance metric averaged
over the episode's steps (navigation: Σ over landmarks of the nearest agent's
distance); **collisions** is the number of (agent, step) pairs in collision, summed
over the agents of the episode; **cost_return** is the env's per-agent cost (collisions
and boundary violations, see the scenarios) summed over agents and steps, the cost
return of a constrained MDP; **violation** is 1 for an episode with any cost (the
share of unsafe episodes, as a mean); **success** is the scenario's success flag at the
episode's last step, averaged over agents; **episodes** is the number of episodes
the means are over. Where the group holds several teams (chasing with
``group_map=all_in_one``), **<team>_episode_reward** is the reward summed over that
team's agents and steps, since the sum over both teams of a game mixes the pursuers'
gain with the evaders' loss.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type

NO_TEAMS: Mapping[str, slice] = MappingProxyType({})


def episode_summaries(
    td: TensorDictBase, group: str, done_mask: torch.Tensor, teams: Mapping[str, slice] = NO_TEAMS
) -> dict[str, torch.Tensor]:
    """Per-episode measures at the steps ``done_mask`` where episodes end, each ``[E]``.

    ``teams`` (team → slice of the group's agent axis, e.g. ``Agents.teams``) adds each
    team's episode reward.
    """
    nxt = td.get("next")
    steps = nxt.get("step_count")[done_mask].squeeze(-1).float()  # [E]
    reward = nxt.get((group, "episode_reward"))[done_mask]  # [E, N, 1]
    collisions = nxt.get((group, "episode_collisions"))[done_mask]
    cost_return = nxt.get((group, "episode_cost"))[done_mask].sum((-2, -1))  # [E]
    distance = nxt.get((group, "episode_distance"))[done_mask]
    success = nxt.get((group, "info", "success"))[done_mask]  # at the episode's last step
    summaries = {
        "episode_reward": reward.sum((-2, -1)),
        "collisions": collisions.sum((-2, -1)),
        "cost_return": cost_return,
        "violation": (cost_return > 0).float(),
        "distance": distance.mean((-2, -1)) / steps,
        "success": success.mean((-2, -1)),
        "length": steps,
    }
    for team, agents in teams.items():
        summaries[f"{team}_episode_reward"] = reward[:, agents].sum((-2, -1))
    return summaries


def completed_episodes(
    batch: TensorDictBase, group: str, teams: Mapping[str, slice] = NO_TEAMS
) -> dict[str, torch.Tensor]:
    """Measures of every episode that ends inside a collected batch."""
    done = batch.get(("next", "done")).squeeze(-1)  # [B, T]
    return episode_summaries(batch, group, done, teams)


def first_episodes(
    rollout: TensorDictBase, group: str, teams: Mapping[str, slice] = NO_TEAMS
) -> dict[str, torch.Tensor]:
    """Measures of the first episode of every world of a ``[B, T]`` rollout."""
    done = rollout.get(("next", "done")).squeeze(-1)  # [B, T]
    first = done & (done.cumsum(-1) == 1)  # only the first end in each world
    if not first.any(-1).all():
        raise ValueError("the rollout is shorter than an episode: some worlds never finished")
    return episode_summaries(rollout, group, first, teams)


def safety_stats(batch: TensorDictBase, group: str) -> dict[str, float]:
    """Safety-layer measures of a collected batch (empty without a layer).

    ``intervention_rate``: share of agent-steps whose action the layer moved;
    ``correction``: mean ‖a* − ã‖; ``infeasible``: share of agent-steps left with a
    linearized violation (the constraints could not all be met).
    """
    safety = batch.get((group, "safety"), None)
    if safety is None:
        return {}
    return {
        "intervention_rate": safety.get("intervened").float().mean().item(),
        "correction": safety.get("correction").mean().item(),
        "infeasible": (safety.get("violation") > 1e-4).float().mean().item(),
    }


def mean_of(summaries: dict[str, torch.Tensor]) -> dict[str, float]:
    """Means over episodes, and their number as ``episodes`` (empty when no episode ended).

    ``episodes`` makes the means of successive batches add up: ``collisions ·
    episodes`` summed over the batches of a run is the number of collisions of all
    its completed episodes.
    """
    count = summaries["length"].numel()
    if count == 0:
        return {}
    means = {name: value.float().mean().item() for name, value in summaries.items()}
    return {**means, "episodes": float(count)}


@torch.no_grad()
def evaluation_rollout(
    env: EnvBase, policy: TensorDictModuleBase, max_steps: int
) -> TensorDictBase:
    """One episode in every world of ``env`` with the deterministic policy, ``[B, T]``."""
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return env.rollout(max_steps, policy, break_when_any_done=False, auto_cast_to_device=True)


def evaluate(
    env: EnvBase,
    policy: TensorDictModuleBase,
    group: str,
    max_steps: int,
    teams: Mapping[str, slice] = NO_TEAMS,
) -> dict[str, float]:
    """Mean measures of one deterministic episode per world (and the safety layer's,
    where the policy has one)."""
    rollout = evaluation_rollout(env, policy, max_steps)
    summaries = first_episodes(rollout, group, teams)
    stats = {**mean_of(summaries), **safety_stats(rollout, group)}
    stats["episode_reward_std"] = summaries["episode_reward"].std().item()
    return stats
