"""Evaluate a checkpoint: ``python -m torchrl_safe_marl.evaluate checkpoint=PATH``.

Runs ``episodes`` deterministic episodes (one per parallel world), prints a table of
the metrics beside a uniformly random policy (on ``navigation``, ``uav`` and
``swarm``, a scripted reference controller that reads the state, so at any ``N``
and with any observation; in games, each trained team against a random opponent), and
saves trajectory plots (PNG) and optionally a GIF.

Options (``key=value``): ``checkpoint`` (a checkpoint file or run directory),
``episodes`` (100), ``plots`` (trajectory plots to save, 4), ``gif`` (false),
``out`` (output directory, default ``<run_dir>/evaluation``), ``seed`` (12345),
``actor`` (``online``, the trained actor, or ``target``, MADDPG's Polyak-averaged
target actor μ', θ' ← (1 − τ)θ' + τθ: an average over the last ~1/τ updates, whose
evaluation varies less from one checkpoint to the next), ``layer`` (evaluate behind the
safety layer of ``conf/safety/layer.yaml``, whatever the run trained with: ``analytic``
for the env's own constraint jacobian, or the path of a saved learned model, a run's
``constraint_model.pt``; it answers "would the layer alone have made this policy safe?";
or ``off``, without the layer the run trained behind: what has its policy itself learned?).

The world it tests in takes the same ``env.*`` overrides as ``train`` (``env.n_agents=5``,
``env.n_obstacles=3``, ``env.spawn_apart=true``), merged into the run's own config:
a policy with local observations can be tested on more agents than it trained with.
``safety.*`` overrides change the layer it is tested behind, the run's own or the one
``layer=`` adds (``safety.iterations=3``, ``safety.margin=0.05``).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.envs import EnvBase

from torchrl_safe_marl.config_dir import compose_option
from torchrl_safe_marl.data_files import CheckpointError
from torchrl_safe_marl.envs.groups import base_env
from torchrl_safe_marl.envs.rendering import render_frame
from torchrl_safe_marl.envs.scripted import scripted_controller
from torchrl_safe_marl.errors import ConfigError
from torchrl_safe_marl.safety import SafetyLayer
from torchrl_safe_marl.training import builders
from torchrl_safe_marl.training.checkpoint import load_checkpoint
from torchrl_safe_marl.training.experiment import Experiment
from torchrl_safe_marl.training.metrics import (
    evaluation_rollout,
    first_episodes,
    mean_of,
    safety_stats,
)
from torchrl_safe_marl.training.plots import plot_trajectories

DEFAULTS = {
    "checkpoint": None,
    "episodes": 100,
    "plots": 4,
    "gif": False,
    "out": None,
    "seed": 12345,
    "actor": "online",
    "layer": None,
}
ACTORS = ("online", "target")
Policy = Callable[[TensorDictBase], TensorDictBase]


RUN_OVERRIDES = ("env", "safety")  # config groups of the run that an evaluation may change


def parse_options(argv: list[str]) -> DictConfig:
    """``key=value`` options over :data:`DEFAULTS`, and ``env.*`` and ``safety.*``
    overrides under ``overrides``; unknown keys are an error naming them."""
    options = OmegaConf.from_dotlist(argv)
    unknown = sorted(set(options) - set(DEFAULTS) - set(RUN_OVERRIDES))
    if unknown:
        raise SystemExit(
            f"unknown option(s) {unknown}; options are {sorted(DEFAULTS)} and "
            f"{', '.join(group + '.*' for group in RUN_OVERRIDES)} overrides of the run's config"
        )
    overrides = {group: options.pop(group) for group in RUN_OVERRIDES if group in options}
    options = OmegaConf.merge(DEFAULTS, options, {"overrides": overrides})
    if options.checkpoint is None:
        raise SystemExit("give the checkpoint to evaluate: checkpoint=PATH")
    if options.layer is False:  # YAML reads ``layer=off`` as false
        options.layer = "off"
    if options.actor not in ACTORS:
        raise SystemExit(f"actor={options.actor!r}: choose one of {list(ACTORS)}")
    return options


def added_layer(cfg: DictConfig, env: EnvBase, layer: str, overrides: DictConfig) -> SafetyLayer:
    """The app's safety layer with ``layer``'s model (``analytic`` or a saved learned
    model), ``safety.*`` of ``overrides`` on top."""
    safety = compose_option("safety", "layer")
    if layer == "analytic":
        safety.model = "analytic"
    elif Path(layer).is_file():
        safety.model, safety.pretrain.load = "learned", layer
    else:
        raise SystemExit(
            f"layer={layer!r}: give 'analytic', 'off' or the path of a constraint_model.pt"
        )
    safety = OmegaConf.merge(safety, overrides.get("safety", {}))
    return builders.build_safety(OmegaConf.merge(cfg, {"safety": safety}), env)


def random_policy(env: EnvBase):
    spec = env.full_action_spec

    def act(td: TensorDictBase) -> TensorDictBase:
        return td.update(spec.rand())

    return act


def with_random_team(policy: Policy, env: EnvBase, group: str, team: slice) -> Policy:
    """``policy`` with one team's actions drawn uniformly at random instead.

    In a game trained by self-play both teams improve together, and their rewards
    against each other say little of either; against a random opponent each trained
    team shows what it learned.
    """
    spec = env.full_action_spec[group, "action"]

    def act(td: TensorDictBase) -> TensorDictBase:
        td = policy(td)
        action = td.get((group, "action")).clone()
        action[..., team, :] = spec.rand()[..., team, :]
        return td.set((group, "action"), action)

    return act


def agent_positions(rollout: TensorDictBase, groups: Iterable[str]) -> torch.Tensor:
    """Every group's agent positions of a rollout, in agent order, ``[B, T, N, D]``."""
    return torch.cat([rollout["next", group, "position"] for group in groups], -2)


def save_gif(rollout: TensorDictBase, env: EnvBase, groups: Iterable[str], path: Path) -> Path:
    """Animation of the first world's first episode (needs imageio, ``pip install .[gif]``)."""
    import imageio.v2 as imageio

    world = base_env(env).simulator.world
    scenario = base_env(env).scenario
    done = rollout["next", "done"][0].squeeze(-1)
    length = int(done.nonzero()[0]) + 1
    agents = agent_positions(rollout, groups)[0, :length].numpy()  # [T, N, D]
    entities = rollout["entity_position"][0, 0].numpy()  # [M, D]
    extent = (
        max(
            float(np.abs(agents[..., :2]).max()), float(np.abs(entities[:, :2]).max(initial=0)), 1.0
        )
        * 1.15
    )
    colors = scenario.entity_colors(world)
    frames = [
        render_frame(
            np.concatenate([step, entities]),
            world.entities.size,
            colors,
            world.n_agents,
            360,
            extent,
        )
        for step in agents
    ]
    imageio.mimsave(path, frames, duration=0.1)
    return path


def _unusable(error: CheckpointError) -> SystemExit:
    """A checkpoint or model file that cannot be read: one line naming it (the stack trace
    with ``HYDRA_FULL_ERROR=1``, as for the training app)."""
    if os.environ.get("HYDRA_FULL_ERROR") == "1":
        raise error
    return SystemExit(f"checkpoint error: {error}")


def evaluation_config(state: dict, options: DictConfig) -> DictConfig:
    """The run's config of ``state`` with the evaluation's overrides and episodes on top;
    the env computes constraints where the run trained behind a layer or ``layer=`` adds one."""
    cfg = OmegaConf.create(state["config"])
    adds_layer = options.layer not in (None, "off")
    return OmegaConf.merge(
        cfg,
        options.overrides,
        {
            "eval": {"episodes": options.episodes},
            "env": {"constraints": bool(cfg.safety.enabled) or adds_layer},
        },
    )


def evaluation_experiment(cfg: DictConfig, state: dict, options: DictConfig) -> Experiment:
    """The evaluation :class:`Experiment` with the checkpoint's policy loaded; a config,
    model file or network-size error ends the command in one line."""
    try:
        experiment = Experiment(cfg, training=False, eval_seed=options.seed)
        experiment.load_policy(state)
    except ConfigError as error:
        raise SystemExit(f"config error: {error}") from None
    except CheckpointError as error:  # a learned model file (safety.pretrain.load)
        raise _unusable(error) from None
    except RuntimeError as error:  # a world override that changes the networks' sizes
        lines = [line.strip() for line in str(error).splitlines() if line.strip()]
        cause = next((line for line in lines if "size mismatch" in line), lines[0])
        raise SystemExit(
            "the checkpoint's networks do not fit the world of "
            f"{OmegaConf.to_container(options.overrides)} (an observation that grows with the "
            f"agents needs local observations, env.num_agent_neighbors): {cause}"
        ) from None
    return experiment


def evaluated_layer(
    cfg: DictConfig, env: EnvBase, options: DictConfig, trained: SafetyLayer | None
) -> SafetyLayer | None:
    """The safety layer the policy is evaluated behind: the run's own (``trained``), none
    (``layer=off``) or the one ``layer=`` adds; errors end the command in one line."""
    if options.layer == "off":
        return None
    if options.layer is None:
        return trained
    try:
        return added_layer(cfg, env, str(options.layer), options.overrides)
    except ConfigError as error:
        raise SystemExit(f"config error: {error}") from None
    except CheckpointError as error:
        raise _unusable(error) from None


def policy_zoo(
    checkpoint: Policy,
    env: EnvBase,
    groups: dict[str, dict[str, slice]],
    cfg: DictConfig,
    group: str,
) -> dict[str, Policy]:
    """The policies compared, by name: the checkpoint's, a uniformly random one, the
    checkpoint's with each team (and, with several groups, each group) random, and the
    scripted controller where the scenario has one."""
    policies = {"checkpoint": checkpoint, "random": random_policy(env)}
    for group, teams in groups.items():
        opponents = {**teams, **({group: slice(None)} if len(groups) > 1 else {})}
        for team, members in opponents.items():
            policies[f"checkpoint, random {team}"] = with_random_team(
                checkpoint, env, group, members
            )
    scripted = scripted_controller(cfg.env.scenario, cfg.env, group)
    if scripted is not None:
        policies["scripted"] = scripted
    return policies


def evaluate_policies(
    env: EnvBase, policies: dict[str, Policy], groups: dict, seed: int, max_steps: int
) -> tuple[dict[str, dict[str, float]], dict[str, TensorDictBase]]:
    """Each policy's metrics and rollout, every rollout from the same ``seed``."""
    results, rollouts = {}, {}
    for name, candidate in policies.items():
        env.set_seed(seed)
        rollouts[name] = evaluation_rollout(env, candidate, max_steps)
        summaries = first_episodes(rollouts[name], groups)
        rewards = summaries["episode_reward"]
        spread = {"episode_reward_std": rewards.std().item()} if rewards.numel() > 1 else {}
        results[name] = {**mean_of(summaries), **spread, **safety_stats(rollouts[name], groups)}
    return results, rollouts


def table_metrics(groups: dict, measured: dict[str, float], behind_layer: bool) -> list[str]:
    """The table's columns: the metrics of ``measured`` (the checkpoint's) in order."""
    metrics = [
        "episode_reward",
        "episode_reward_std",
        *(f"{group}_episode_reward" for group in groups if len(groups) > 1),
        *(f"{team}_episode_reward" for teams in groups.values() for team in teams),
        "collisions",
        "cost_return",
        "violation",
        "distance",
        "success",
        *(  # per-agent rates, where measured (reach and success: agents with goals)
            rate for rate in ("safety_rate", "reach_rate", "success_rate") if rate in measured
        ),
        "length",
    ]
    metrics += sorted(key for key in measured if key.startswith("final_"))
    if behind_layer:
        metrics += ["correction", "infeasible"]
    return metrics


def print_table(results: dict[str, dict[str, float]], metrics: list[str]) -> None:
    """A markdown table of ``metrics``, one row a policy (``–`` where not measured)."""
    print("| policy | " + " | ".join(metrics) + " |")
    print("|---" * (len(metrics) + 1) + "|")
    for name, values in results.items():
        cells = (f"{values[m]:.2f}" if m in values else "–" for m in metrics)
        print(f"| {name} | " + " | ".join(cells) + " |")


def save_plots(
    rollout: TensorDictBase, env: EnvBase, groups: dict, count: int, scenario: str, out: Path
) -> None:
    """Trajectory plots of the first ``count`` worlds' first episodes, each path printed."""
    base = base_env(env)
    simulator = getattr(base, "simulator", None)  # the particle world's (sizes to draw)
    radii = None if simulator is None else simulator.world.entities.size
    rewards = sum(rollout["next", group, "reward"].sum((-2, -1)) for group in groups)  # [B, T]
    positions = agent_positions(rollout, groups)
    done = rollout["next", "done"].squeeze(-1)
    for index in range(count):
        length = int(done[index].nonzero()[0]) + 1
        path = plot_trajectories(
            positions[index, :length].numpy(),
            rollout["entity_position"][index, 0].numpy(),
            out / f"trajectory_{index}.png",
            agent_radius=None if radii is None else float(radii[0]),
            entity_radii=None if radii is None else radii[base.n_agents :],
            title=f"{scenario}, episode reward {rewards[index, :length].sum():.1f}",
        )
        print(f"trajectory plot: {path}")


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    """Evaluate ``checkpoint=PATH`` (see the module docstring); the metrics of each policy.

    A checkpoint (or ``layer=`` model file) that is missing, truncated, corrupted, foreign
    or holds anything but data ends the command with one line naming the file: it is read
    with ``torch.load(weights_only=True)``, so nothing in it runs.
    """
    options = parse_options(sys.argv[1:] if argv is None else argv)
    try:
        state = load_checkpoint(options.checkpoint)
    except CheckpointError as error:
        raise _unusable(error) from None
    out = Path(options.out or Path(OmegaConf.create(state["config"]).run_dir) / "evaluation")
    out.mkdir(parents=True, exist_ok=True)
    cfg = evaluation_config(state, options)
    experiment = evaluation_experiment(cfg, state, options)
    torch.manual_seed(options.seed)
    algorithm, env = experiment.algorithm, experiment.eval_env
    groups, actor = algorithm.teams, algorithm.actor
    if options.actor == "target":
        params = algorithm.target_actor_state(state.get("loss", {}))
        if params is None:
            raise SystemExit(f"actor=target: the {cfg.algo.name} checkpoint has no target actor")
        actor.load_state_dict(params)
    safety = evaluated_layer(cfg, env, options, algorithm.safety)
    checkpoint = actor if safety is None else TensorDictSequential(actor, safety)
    policies = policy_zoo(checkpoint, env, groups, cfg, algorithm.agents.group)
    results, rollouts = evaluate_policies(env, policies, groups, options.seed, cfg.env.max_steps)
    metrics = table_metrics(groups, results["checkpoint"], safety is not None)
    print(
        f"{options.episodes} episodes of {cfg.env.scenario}, checkpoint {options.checkpoint} "
        f"({state['counters']['frames']} frames, {options.actor} actor"
        f"{'' if options.layer is None else ', behind the layer ' + str(options.layer)})\n"
    )
    print_table(results, metrics)
    count = min(options.plots, options.episodes)
    save_plots(rollouts["checkpoint"], env, groups, count, cfg.env.scenario, out)
    if options.gif:
        gif = save_gif(rollouts["checkpoint"], env, groups, out / "episode_0.gif")
        print(f"animation:       {gif}")
    return results


if __name__ == "__main__":
    main()
