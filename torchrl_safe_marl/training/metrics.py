"""Episode metrics from collected batches and evaluation rollouts.

The env carries ``EpisodeSum`` totals (see :func:`~.builders.build_env`) and a
``StepCounter``; at each step where an episode ends they hold that episode's sums.
The reported measures follow seed 003: **episode reward** is the reward summed over
agents and steps; **distance** is the scenario's per-step distance metric averaged
over the episode's steps (navigation: Σ over landmarks of the nearest agent's
distance); **collisions** is the scenario's per-step ``collisions`` metric (the
entities each agent overlaps that it must not) summed over agents and steps;
**final_distance** (and **final_<name>** for every other ``*distance`` metric of the
scenario, e.g. speaker–listener's ``centre_distance``) is its value at the episode's
last step, averaged over agents; **cost_return** is the env's per-agent cost
(collisions and boundary violations, see the scenarios) summed over agents and steps,
the cost return of a constrained MDP; **violation** is 1 for an episode with any cost (the
share of unsafe episodes, as a mean); **success** is the scenario's success flag at the
episode's last step, averaged over agents; the per-agent rates of the swarm papers
(GCBF, GCBF+): **safety_rate** is the share of the episode's agents never in a
collision (their ``collisions`` summed over the episode is 0), **reach_rate** the share
within their goal radius at the episode's last step (the scenario's per-agent
``reached`` metric) and **success_rate** the share with both, the last two only for
scenarios whose agents publish ``reached`` (those with per-agent goals) and over the
agents of the groups that do; **episodes** is the number of episodes the means are
over. Where the group holds several teams (chasing with
``group_map=all_in_one``), **<team>_episode_reward** is the reward summed over that
team's agents and steps, since the sum over both teams of a game mixes the pursuers'
gain with the evaders' loss; with several groups of agents (speaker and listener,
adversaries and good agents) the measures are over every agent of every group and
**<group>_episode_reward** is each group's.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type

NO_TEAMS: Mapping[str, slice] = MappingProxyType({})
# the groups of agents measured, each with its teams (team → slice of the group's agents)
Groups = Mapping[str, Mapping[str, slice]]


def as_groups(group: str | Groups, teams: Mapping[str, slice] = NO_TEAMS) -> Groups:
    """``group`` as a mapping group → teams (one group named by a string has ``teams``)."""
    return {group: teams} if isinstance(group, str) else group


def episode_summaries(
    td: TensorDictBase,
    group: str | Groups,
    done_mask: torch.Tensor,
    teams: Mapping[str, slice] = NO_TEAMS,
) -> dict[str, torch.Tensor]:
    """Per-episode measures at the steps ``done_mask`` where episodes end, each ``[E]``.

    ``group`` is a group of agents, or several (group → its teams): the measures are
    then over every agent of every group, and each group's episode reward is added as
    ``<group>_episode_reward``. ``teams`` (team → slice of the group's agent axis, e.g.
    ``Agents.teams``) adds each team's episode reward.
    """
    groups = as_groups(group, teams)
    nxt = td.get("next")
    steps = nxt.get("step_count")[done_mask].squeeze(-1).float()  # [E]

    def per_agent(*key: str) -> dict[str, torch.Tensor]:  # group → [E, n_g, 1]
        return {g: nxt.get((g, *key))[done_mask] for g in groups}

    reward = per_agent("episode_reward")
    cost_return = sum(value.sum((-2, -1)) for value in per_agent("episode_cost").values())
    distance = torch.cat(list(per_agent("episode_distance").values()), -2)
    success = torch.cat(list(per_agent("info", "success").values()), -2)  # at the last step
    collisions = per_agent("episode_collisions")
    never_collided = {g: value == 0 for g, value in collisions.items()}  # group → [E, n_g, 1]
    summaries = {
        "episode_reward": sum(value.sum((-2, -1)) for value in reward.values()),
        "collisions": sum(value.sum((-2, -1)) for value in collisions.values()),
        "cost_return": cost_return,
        "violation": (cost_return > 0).float(),
        "distance": distance.mean((-2, -1)) / steps,
        "success": success.mean((-2, -1)),
        "safety_rate": torch.cat(list(never_collided.values()), -2).float().mean((-2, -1)),
        "length": steps,
    }
    goal_groups = [g for g in groups if nxt.get((g, "info", "reached"), None) is not None]
    if goal_groups:  # agents with goals of their own: at the last step, within its radius
        reached = torch.cat([nxt.get((g, "info", "reached"))[done_mask] for g in goal_groups], -2)
        reached = reached > 0  # [E, n, 1], n: the agents of goal_groups
        safe = torch.cat([never_collided[g] for g in goal_groups], -2)  # [E, n, 1]
        summaries["reach_rate"] = reached.float().mean((-2, -1))
        summaries["success_rate"] = (reached & safe).float().mean((-2, -1))
    info_names = nxt.get((next(iter(groups)), "info")).keys()
    for name in (name for name in info_names if name.endswith("distance")):
        at_end = torch.cat(list(per_agent("info", name).values()), -2)  # at the last step
        summaries[f"final_{name}"] = at_end.mean((-2, -1))
    for g, group_teams in groups.items():
        if len(groups) > 1:
            summaries[f"{g}_episode_reward"] = reward[g].sum((-2, -1))
        for team, agents in group_teams.items():
            summaries[f"{team}_episode_reward"] = reward[g][:, agents].sum((-2, -1))
    return summaries


def completed_episodes(
    batch: TensorDictBase, group: str | Groups, teams: Mapping[str, slice] = NO_TEAMS
) -> dict[str, torch.Tensor]:
    """Measures of every episode that ends inside a collected batch."""
    done = batch.get(("next", "done")).squeeze(-1)  # [B, T]
    return episode_summaries(batch, group, done, teams)


def first_episodes(
    rollout: TensorDictBase, group: str | Groups, teams: Mapping[str, slice] = NO_TEAMS
) -> dict[str, torch.Tensor]:
    """Measures of the first episode of every world of a ``[B, T]`` rollout."""
    done = rollout.get(("next", "done")).squeeze(-1)  # [B, T]
    first = done & (done.cumsum(-1) == 1)  # only the first end in each world
    if not first.any(-1).all():
        raise ValueError("the rollout is shorter than an episode: some worlds never finished")
    return episode_summaries(rollout, group, first, teams)


def safety_stats(batch: TensorDictBase, group: str | Groups) -> dict[str, float]:
    """Safety-layer measures of a collected batch (empty without a layer), over the
    agents of every group the layer acts on.

    ``intervention_rate``: share of agent-steps whose action the layer moved;
    ``correction``: mean ‖a* − ã‖; ``infeasible``: share of agent-steps left with a
    linearized violation (the constraints could not all be met).
    """
    layers = [batch.get(("next", g, "safety"), None) for g in as_groups(group)]
    layers = [safety for safety in layers if safety is not None]
    if not layers:
        return {}

    def mean(name: str, value=lambda x: x) -> float:
        return torch.cat([value(s.get(name)).float().flatten() for s in layers]).mean().item()

    return {
        "intervention_rate": mean("intervened"),
        "correction": mean("correction"),
        "infeasible": mean("violation", lambda violation: violation > 1e-4),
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
    group: str | Groups,
    max_steps: int,
    teams: Mapping[str, slice] = NO_TEAMS,
) -> dict[str, float]:
    """Mean measures of one deterministic episode per world (and the safety layer's,
    where the policy has one)."""
    rollout = evaluation_rollout(env, policy, max_steps)
    summaries = first_episodes(rollout, group, teams)
    stats = {**mean_of(summaries), **safety_stats(rollout, group)}
    if summaries["episode_reward"].numel() > 1:  # no spread of a single episode
        stats["episode_reward_std"] = summaries["episode_reward"].std().item()
    return stats
