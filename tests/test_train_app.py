"""The Hydra training app: config composition, errors, a tiny run, resume, evaluation."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from app_config import CONF, TINY_RUN, compose_config
from torch.utils.tensorboard import SummaryWriter

from torchrl_safe_marl import evaluate, report
from torchrl_safe_marl.algorithms import MADDPG
from torchrl_safe_marl.envs.groups import agents_of, groups_of
from torchrl_safe_marl.errors import ConfigError
from torchrl_safe_marl.train import train
from torchrl_safe_marl.training import builders
from torchrl_safe_marl.training.checkpoint import load_checkpoint

TINY = [
    *TINY_RUN,
    "collector.total_frames=400",
    "eval.interval_frames=200",
    "checkpoint.interval_frames=200",
]


def _group_options(group: str) -> list[str]:
    return sorted(path.stem for path in (CONF / group).glob("*.yaml"))


GROUP_OPTIONS = [
    (group, option)
    for group in ("env", "collector", "algo", "critic", "exploration", "safety", "logger")
    for option in _group_options(group)
]


@pytest.mark.parametrize(("group", "option"), GROUP_OPTIONS)
def test_every_config_group_option_composes(group: str, option: str) -> None:
    overrides = [f"{group}={option}"]
    if option == "iddpg":
        overrides.append("critic=independent")
    cfg = compose_config(overrides)
    assert cfg[group]


@pytest.mark.parametrize("option", _group_options("env"))
def test_every_env_config_builds_its_env(option: str) -> None:
    env = builders.build_env(compose_config([f"env={option}"]), seed=0, num_envs=2)
    assert env.batch_size == (2,)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["critic=knn", "critic.k=3", "env.n_agents=3"], "critic.k=3"),
        (["critic=centralized", "+critic.k=2"], "critic.k: not a parameter of critic=centralized"),
        (["critic=knn", "+critic.num_cell=[8]"], "critic.num_cell: not a parameter of critic=knn"),
        (["+critic.group=robots"], "critic.group: not a parameter"),
        (["algo=iddpg", "critic=centralized"], "critic=independent"),
        (["env.scenario=spread"], "env.scenario='spread'"),
        (["collector.frames_per_batch=1001"], "collector.frames_per_batch"),
        (["algo.gamma=1.5"], "algo.gamma"),
        (["exploration.kind=boltzmann"], "exploration.kind='boltzmann'"),
        (["collector.kind=async"], "collector.kind='async'"),
        (["collector=multi_sync", "collector.num_workers=3"], "collector.num_workers=3"),
        (["collector=multi_sync", "collector.num_workers=0"], "collector.num_workers"),
        (["exploration=ou", "exploration.theta=-1"], "exploration: theta must be positive"),
        (["+exploration.scale=2"], "exploration: .*unexpected keyword argument 'scale'"),
        (["safety=layer", "safety.solver=newton"], "safety.solver='newton' is unknown"),
        (["safety=layer", "safety.model=exact"], "safety.model='exact' is unknown"),
        (["env.n_agents=0"], "env: n_agents must be at least 1, got 0"),
    ],
)
def test_bad_config_fails_early_naming_the_key(
    overrides: list[str], message: str, tmp_path: Path
) -> None:
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        train(compose_config([*TINY, *overrides], tmp_path))


def test_unknown_scenario_parameter_fails_naming_it(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="n_agent_radius"):
        train(compose_config([*TINY, "+env.n_agent_radius=3"], tmp_path))


def test_tiny_run_writes_logs_and_checkpoints(tmp_path: Path) -> None:
    stats = train(compose_config(TINY, tmp_path))
    assert set(stats) >= {"episode_reward", "collisions", "distance"}
    assert torch.isfinite(torch.tensor(stats["episode_reward"]))
    checkpoints = sorted((tmp_path / "checkpoints").glob("checkpoint_*.pt"))
    assert [path.name for path in checkpoints] == [
        "checkpoint_000000200.pt",
        "checkpoint_000000400.pt",
    ]
    steps, rewards = report.read_scalars(tmp_path)["eval/episode_reward"]
    assert list(steps) == [200, 400]  # the last round's evaluation is the final one, once
    assert rewards[-1] == pytest.approx(stats["episode_reward"])
    state = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    counters = state["counters"]
    assert (counters["frames"], counters["updates"]) == (400, 6)  # rounds at 200, 300, 400 frames
    assert counters["cost"] >= 0.0  # the cost of every collected frame, summed


def test_resume_continues_counters_and_keeps_earlier_checkpoints(tmp_path: Path) -> None:
    first = tmp_path / "first"
    train(compose_config(TINY, first))
    second = tmp_path / "second"
    overrides = [*TINY, "collector.total_frames=600", f"resume={first / 'checkpoints' / 'last.pt'}"]
    train(compose_config(overrides, second))
    state = load_checkpoint(second / "checkpoints" / "last.pt")
    assert state["counters"]["frames"] == 600
    assert state["counters"]["updates"] == 6 + 4
    assert (first / "checkpoints" / "checkpoint_000000400.pt").is_file()


def test_resume_from_a_missing_checkpoint_names_the_path(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nowhere.pt"):
        train(compose_config([*TINY, f"resume={tmp_path / 'nowhere.pt'}"], tmp_path))


@pytest.mark.parametrize(
    "overrides",
    [
        ["exploration=ou", "critic=knn"],
        ["exploration=param_noise"],
        ["algo=iddpg", "critic=independent"],
    ],
)
def test_other_components_train_end_to_end(overrides: list[str], tmp_path: Path) -> None:
    stats = train(compose_config([*TINY, *overrides], tmp_path))
    assert torch.isfinite(torch.tensor(stats["episode_reward"]))


def test_evaluate_prints_metrics_and_saves_trajectory_plots(tmp_path: Path, capsys) -> None:
    train(compose_config(TINY, tmp_path))
    results = evaluate.main(
        [f"checkpoint={tmp_path}", "episodes=3", "plots=2", f"out={tmp_path / 'eval'}"]
    )
    assert set(results) == {"checkpoint", "random", "scripted"}
    assert sorted(p.name for p in (tmp_path / "eval").glob("*.png")) == [
        "trajectory_0.png",
        "trajectory_1.png",
    ]
    assert "| checkpoint |" in capsys.readouterr().out


def test_evaluate_target_actor_loads_the_polyak_averaged_parameters(tmp_path: Path) -> None:
    train(compose_config(TINY, tmp_path))
    options = ["episodes=3", "plots=0", f"out={tmp_path / 'eval'}"]
    online = evaluate.main([f"checkpoint={tmp_path}", *options])["checkpoint"]
    target = evaluate.main([f"checkpoint={tmp_path}", "actor=target", *options])["checkpoint"]
    assert online["episode_reward"] != target["episode_reward"]  # τ = 0.01: μ' lags μ

    state = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    loss = state["loss"]
    for key in [k for k in loss if k.startswith("actor_network_params.")]:
        loss["target_" + key] = loss[key].clone()  # a target actor equal to the online one
    torch.save(state, tmp_path / "target_is_online.pt")
    same = evaluate.main(
        [f"checkpoint={tmp_path / 'target_is_online.pt'}", "actor=target", *options]
    )
    assert same["checkpoint"] == online


def test_evaluate_behind_an_added_layer_or_without_the_runs_own(
    tmp_path: Path,
) -> None:
    pretrain = ["safety.pretrain.episodes=40", "safety.pretrain.epochs=2"]
    safe_run, plain_run = tmp_path / "safe", tmp_path / "plain"
    safe_run.mkdir()
    train(compose_config([*TINY, "safety=learned", *pretrain], safe_run))
    train(compose_config(TINY, plain_run))
    options = [f"checkpoint={plain_run}", "episodes=50", "plots=0", f"out={tmp_path / 'eval'}"]
    alone = evaluate.main(options)["checkpoint"]
    model = safe_run / "constraint_model.pt"
    for layer in ("analytic", model):
        behind = evaluate.main([*options, f"layer={layer}"])["checkpoint"]
        assert behind["collisions"] < alone["collisions"], layer
    with pytest.raises(SystemExit, match="layer='nowhere.pt'"):
        evaluate.main([*options, "layer=nowhere.pt"])
    safe_options = [f"checkpoint={safe_run}", *options[1:]]
    own_layer = evaluate.main(safe_options)["checkpoint"]
    without = evaluate.main([*safe_options, "layer=off"])["checkpoint"]
    assert without["collisions"] > own_layer["collisions"]


def test_a_random_team_replaces_only_that_teams_actions() -> None:
    cfg = compose_config(["env=tag_3v1", "env.num_envs=6"])
    env = builders.build_env(cfg, seed=0)
    teams = agents_of(env).teams

    def still(td):
        return td.set(("agents", "action"), torch.zeros(6, 4, 2))

    torch.manual_seed(0)
    td = evaluate.with_random_team(still, env, "agents", teams["adversary"])(env.reset())
    action = td["agents", "action"]
    assert (action[:, 3:] == 0).all()
    assert (action[:, :3] != 0).all() and action[:, :3].abs().max() <= 1


def test_evaluate_rejects_an_unknown_actor_naming_it(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="actor='best'"):
        evaluate.main([f"checkpoint={tmp_path}", "actor=best"])


def test_command_line_config_error_is_one_line_naming_the_key(tmp_path: Path) -> None:
    command = [sys.executable, "-m", "torchrl_safe_marl.train", "critic=knn", "critic.k=5"]
    command.append(f"hydra.run.dir={tmp_path}")
    result = subprocess.run(command, capture_output=True, text=True, cwd=CONF.parent, check=False)
    assert result.returncode == 1
    assert "config error: critic.k=5 must satisfy 1 <= k < env.n_agents=3" in result.stderr
    assert "Traceback" not in result.stderr


def test_report_reads_back_runs_of_a_sweep(tmp_path: Path) -> None:
    for seed in (0, 1):
        run_dir = tmp_path / f"{seed}_seed={seed}"
        train(compose_config([*TINY, f"seed={seed}"], run_dir))
        (run_dir / ".hydra").mkdir()
        (run_dir / ".hydra" / "overrides.yaml").write_text(f"- seed={seed}\n- critic=centralized\n")
    table = report.main([str(tmp_path)])
    assert "| default | 2 |" in table  # the override shared by every run names no setting
    assert (tmp_path / "eval_episode_reward.png").is_file()


def _logged_run(run_dir: Path, overrides: list[str], rewards: list[float]) -> None:
    """A run directory as a sweep leaves it: overrides and an eval reward curve."""
    with SummaryWriter(str(run_dir / "tensorboard")) as writer:
        for step, reward in enumerate(rewards):
            writer.add_scalar("eval/episode_reward", reward, step)
    (run_dir / ".hydra").mkdir(parents=True)
    (run_dir / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))


def test_report_reads_several_sweeps_as_one_study(tmp_path: Path) -> None:
    first, later = tmp_path / "first", tmp_path / "later"
    for seed, final in ((0, -3.0), (1, -5.0)):
        _logged_run(first / str(seed), ["buffer.batch_size=1250", f"seed={seed}"], [-9.0, final])
    _logged_run(later / "0", ["buffer.batch_size=25600", "seed=0"], [-9.0, -1.0])
    table = report.main([str(first), str(later), str(first)])  # a directory named twice counts once
    assert "| buffer.batch_size=1250 | 2 | -4.00 ± 1.00 |" in table
    assert "| buffer.batch_size=25600 | 1 | -1.00 ± 0.00 |" in table
    assert (first / "report.md").is_file()
    with pytest.raises(SystemExit, match="no such directory: .*absent"):
        report.main([str(first), str(tmp_path / "absent")])


def test_safety_layer_run_logs_interventions_and_corrections(tmp_path: Path) -> None:
    cfg = compose_config([*TINY, "safety=layer", "logger=csv"], tmp_path)
    stats = train(cfg)
    assert torch.isfinite(torch.tensor(stats["episode_reward"]))
    scalars = tmp_path / "csv" / "scalars" / "train"
    assert (scalars / "intervention_rate.csv").is_file() and (scalars / "correction.csv").is_file()


LAYER = ["safety=layer", "env.num_envs=8", "safety.margin=0.5"]


def _rollout_through_the_layer() -> tuple:
    """Ten steps of 8 worlds with the noisy policy and a layer that intervenes often."""
    cfg = compose_config(LAYER)
    env = builders.build_env(cfg, seed=0)
    algorithm = MADDPG(cfg, env, builders.build_safety(cfg, env))
    return env, env.rollout(10, algorithm.collection_policy)


def _stored(env, rollout, *overrides: str):
    """What MADDPG configured with ``overrides`` stores of ``rollout``."""
    cfg = compose_config([*LAYER, *overrides])
    return MADDPG(cfg, env, builders.build_safety(cfg, env)).process_batch(rollout)


def test_safety_layer_in_the_policy_keeps_the_raw_action_and_executes_the_safe_one() -> None:
    env, rollout = _rollout_through_the_layer()
    executed, raw = rollout["agents", "action"], rollout["next", "agents", "safety", "action_raw"]
    moved = rollout["next", "agents", "safety", "intervened"].squeeze(-1)
    assert moved.any()
    assert not torch.allclose(executed[moved], raw[moved])
    # the env stepped with the executed action: its velocity change follows a*, not ã
    velocity = rollout["agents", "velocity"]
    next_velocity = rollout["next", "agents", "velocity"]
    position = rollout["agents", "position"]
    gaps = torch.cdist(position, position) + torch.eye(3) * 1e3
    contact_free = gaps.min(-1).values > 0.35  # [B, T, N]: no contact force on the agent
    expected = velocity * 0.75 + 5.0 * executed * 0.1
    assert torch.allclose(next_velocity[contact_free], expected[contact_free], atol=1e-4)


@pytest.mark.parametrize(
    ("critic_action", "stored"),
    [("executed", ("agents", "action")), ("proposed", ("next", "agents", "safety", "action_raw"))],
)
def test_replay_buffer_stores_the_action_named_by_algo_critic_action(
    critic_action: str, stored: tuple[str, ...]
) -> None:
    env, rollout = _rollout_through_the_layer()
    assert rollout["next", "agents", "safety", "intervened"].any()
    keys = MADDPG.replay_keys(groups_of(env))
    transitions = _stored(env, rollout, f"algo.critic_action={critic_action}")
    assert set(transitions.keys(True, True)) == set(rollout.select(*keys).keys(True, True))
    torch.testing.assert_close(transitions["agents", "action"], rollout[stored].reshape(-1, 3, 2))


def test_correction_penalty_charges_the_stored_reward_for_each_correction() -> None:
    env, rollout = _rollout_through_the_layer()
    plain = _stored(env, rollout, "algo.correction_penalty=0")
    charged = _stored(env, rollout, "algo.correction_penalty=2.0")
    correction = rollout["next", "agents", "safety", "correction"].reshape(-1, 3, 1)
    assert (correction > 0).any()
    torch.testing.assert_close(
        charged["next", "agents", "reward"], plain["next", "agents", "reward"] - 2.0 * correction
    )


def test_unknown_critic_action_fails_early_naming_the_key(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="algo.critic_action='raw'"):
        train(compose_config([*TINY, "safety=layer", "algo.critic_action=raw"], tmp_path))


def test_learned_safety_model_is_fitted_saved_and_restored_by_evaluate(tmp_path: Path) -> None:
    pretrain = ["safety.pretrain.episodes=40", "safety.pretrain.epochs=2"]
    train(
        compose_config(
            [*TINY, "safety=layer", "safety.model=learned", "env=uav", *pretrain], tmp_path
        )
    )
    assert (tmp_path / "constraint_model.pt").is_file()
    results = evaluate.main([f"checkpoint={tmp_path}", "episodes=3", "plots=0"])
    assert torch.isfinite(torch.tensor(results["checkpoint"]["episode_reward"]))


def test_analytic_safety_on_a_scenario_without_jacobian_names_the_scenario(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="'unicycle'"):
        train(compose_config([*TINY, "safety=layer", "env=unicycle"], tmp_path))
