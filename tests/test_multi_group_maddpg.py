"""MADDPG over several groups of agents: critics that see every group, actors kept apart."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from app_config import TINY_RUN, compose_config
from tensordict import TensorDict

from torchrl_safe_marl import evaluate
from torchrl_safe_marl.algorithms import MADDPG
from torchrl_safe_marl.envs.groups import agents_of, groups_of
from torchrl_safe_marl.errors import ConfigError
from torchrl_safe_marl.modules import make_actor, make_critic
from torchrl_safe_marl.objectives import MADDPGLoss, MultiGroupMADDPGLoss
from torchrl_safe_marl.training import builders
from torchrl_safe_marl.training.experiment import Experiment

# two groups whose sizes differ: 2 agents observing 5 and acting in 2, 1 agent 3 and 4
GROUPS = {"red": (2, 5, 2), "blue": (1, 3, 4)}
BATCH = 8


def _loss() -> MultiGroupMADDPGLoss:
    torch.manual_seed(0)
    losses = {}
    for group, (n, obs, act) in GROUPS.items():
        others = {name: sizes for name, sizes in GROUPS.items() if name != group}
        losses[group] = MADDPGLoss(
            make_actor(obs, act, n, group=group),
            make_critic("centralized", obs, act, n, group=group, context_groups=others),
            group=group,
        )
    loss = MultiGroupMADDPGLoss(losses)
    loss.make_value_estimator(gamma=0.9)
    return loss


def _batch() -> TensorDict:
    def step() -> TensorDict:
        return TensorDict(
            {
                group: TensorDict({"observation": torch.randn(BATCH, n, obs)}, [BATCH, n])
                for group, (n, obs, _) in GROUPS.items()
            },
            [BATCH],
        )

    batch, nxt = step(), step()
    for group, (n, _, act) in GROUPS.items():
        batch[group, "action"] = torch.rand(BATCH, n, act) * 2 - 1
        nxt[group, "reward"] = torch.randn(BATCH, n, 1)
        nxt[group, "done"] = torch.zeros(BATCH, n, 1, dtype=torch.bool)
        nxt[group, "terminated"] = torch.zeros(BATCH, n, 1, dtype=torch.bool)
    batch["next"] = nxt
    return batch


def test_the_critic_of_each_group_reads_every_groups_observations_and_actions() -> None:
    loss = _loss()
    batch = _batch()
    critic = loss.group_losses["red"].value_network
    assert {("blue", "observation"), ("blue", "action")} <= set(critic.in_keys)
    value = critic(batch.clone())["red", "state_action_value"]
    other = batch.clone()
    other["blue", "action"] = -other["blue", "action"]
    assert not torch.allclose(critic(other)["red", "state_action_value"], value)


def test_the_target_of_each_group_uses_every_groups_target_actions() -> None:
    loss = _loss()
    batch = loss.target_next_actions(_batch())
    for group, group_loss in loss.group_losses.items():
        expected = group_loss._target_actor_network(batch["next"].clone())[group, "action"]
        torch.testing.assert_close(batch["next", group, "action"], expected)
    assert ("next", "red", "action") not in _batch().keys(True)  # the caller's batch is kept


def test_one_groups_actor_loss_reaches_only_its_own_actor() -> None:
    loss = _loss()
    out = loss(_batch())
    assert set(out.keys()) >= {"loss_actor_red", "loss_value_red", "loss_actor_blue"}
    for group in GROUPS:
        loss.zero_grad(set_to_none=True)
        out[f"loss_actor_{group}"].backward(retain_graph=True)
        for other, group_loss in loss.group_losses.items():
            grads = [p.grad for p in group_loss.actor_network_params.values(True, True)]
            touched = any(g is not None and g.abs().sum() > 0 for g in grads)
            assert touched == (other == group), (group, other)
            critic = group_loss.value_network_params.values(True, True)
            assert all(p.grad is None or p.grad.abs().sum() == 0 for p in critic)


TINY = [
    *TINY_RUN,
    "collector.total_frames=400",
    "eval.interval_frames=200",
    "env=tag",
    "env.group_map=teams",
    "env.observation_layout=mpe",  # mpe2's observations: the groups' sizes differ
]


def test_adversaries_and_good_agents_train_together_as_two_groups(tmp_path: Path) -> None:
    experiment = Experiment(compose_config([*TINY, "logger=none"], tmp_path))
    algorithm = experiment.algorithm
    assert isinstance(algorithm, MADDPG) and list(algorithm.groups) == ["adversary", "agent"]
    assert isinstance(algorithm.loss, MultiGroupMADDPGLoss)
    before = {
        group: [p.clone() for p in loss.actor_network_params.values(True, True)]
        for group, loss in algorithm.loss.group_losses.items()
    }
    stats = experiment.run()
    assert {"adversary_episode_reward", "agent_episode_reward", "cost_return"} <= set(stats)
    for group, loss in algorithm.loss.group_losses.items():
        after = list(loss.actor_network_params.values(True, True))
        assert any(not torch.equal(a, b) for a, b in zip(after, before[group])), group
    stored = set(experiment.buffer.sample().keys(True, True))
    assert {("adversary", "action"), ("agent", "action"), ("next", "agent", "reward")} <= stored


def test_evaluate_plays_each_trained_group_against_a_random_one(tmp_path: Path, capsys) -> None:
    Experiment(compose_config([*TINY, "logger=none"], tmp_path)).run()
    results = evaluate.main([f"checkpoint={tmp_path}", "episodes=4", "plots=1"])
    assert {"checkpoint, random adversary", "checkpoint, random agent"} <= set(results)
    assert "adversary_episode_reward" in capsys.readouterr().out
    assert (tmp_path / "evaluation" / "trajectory_0.png").is_file()
    target = evaluate.main([f"checkpoint={tmp_path}", "episodes=4", "plots=0", "actor=target"])
    assert target["checkpoint"]["episode_reward"] != results["checkpoint"]["episode_reward"]


def test_the_knn_critic_works_within_each_group(tmp_path: Path) -> None:
    cfg = compose_config(
        [*TINY, "env.n_pursuers=3", "env.n_evaders=3", "critic=knn", "critic.k=2", "logger=none"],
        tmp_path,
    )
    stats = Experiment(cfg).run()
    assert torch.isfinite(torch.tensor(stats["episode_reward"]))


@pytest.mark.parametrize("algo", ["maddpg_lagrangian", "reinforce"])
def test_one_group_algorithms_refuse_several_groups_naming_them(algo: str, tmp_path: Path) -> None:
    overrides = [*TINY, f"algo={algo}"]
    if algo == "reinforce":
        overrides = [o for o in overrides if not o.startswith("collector.init_random")]
        overrides += ["collector.init_random_frames=0"]
    with pytest.raises(ConfigError, match=f"algo={algo} trains one group.*adversary"):
        Experiment(compose_config(overrides, tmp_path))


def test_groups_of_lists_every_group_with_its_sizes() -> None:
    env = builders.build_env(compose_config(["env=tag", "env.group_map=teams"]), seed=0)
    groups = groups_of(env)
    assert [(g.group, g.n_agents) for g in groups.values()] == [("adversary", 3), ("agent", 1)]
    with pytest.raises(ValueError, match="needs one group"):
        agents_of(env)


def test_each_group_acts_through_its_own_safety_layer(tmp_path: Path) -> None:
    experiment = Experiment(compose_config([*TINY, "safety=layer", "logger=none"], tmp_path))
    layers = list(experiment.algorithm.safety)
    assert [layer.group for layer in layers] == ["adversary", "agent"][: len(layers)]
    batch = experiment.collect()
    assert ("next", "adversary", "safety", "action_raw") in batch.keys(True)
    stats = experiment.train_round(batch)
    assert all(torch.isfinite(torch.tensor(v)) for v in stats.values())


def test_a_learned_layer_with_several_groups_is_refused_naming_the_model(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="safety.model=learned with several groups"):
        Experiment(compose_config([*TINY, "safety=learned"], tmp_path))
