"""The training app's config for tests, composed from ``conf/`` as Hydra composes it."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from hydra import compose, initialize_config_dir
from omegaconf import DictConfig, open_dict

from torchrl_safe_marl.envs.groups import groups_of
from torchrl_safe_marl.training import builders
from torchrl_safe_marl.training.metrics import evaluate

CONF = Path(__file__).resolve().parents[1] / "conf"

# A training run of a few seconds: 100-frame rounds of 4 worlds, a small buffer and
# minibatch, 4 evaluation episodes; each test adds its frames and intervals.
TINY_RUN = [
    "collector.frames_per_batch=100",
    "collector.init_random_frames=200",
    "env.num_envs=4",
    "buffer.batch_size=32",
    "buffer.size=1000",
    "train.updates_per_batch=2",
    "eval.episodes=4",
    "progress_bar=false",
]


def compose_config(overrides: Sequence[str] = (), run_dir: Path | str | None = None) -> DictConfig:
    """``conf/config.yaml`` with ``overrides``, and ``run_dir`` set as a Hydra run sets it.

    One intra-op thread, since the suite runs a test per core (``pytest -n 2``).
    """
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=["torch_threads=1", *overrides])
    with open_dict(cfg):
        cfg.run_dir = str(run_dir or "unused")
    return cfg


def steps_of(counters: dict) -> tuple[int, int]:
    """The frames collected and the gradient steps taken, of a checkpoint's counters."""
    return counters["frames"], counters["updates"]


def learning_run(frames: int) -> list[str]:
    """The overrides of a learning test's run: ``frames`` env frames, one evaluation on
    200 worlds at the end, nothing logged."""
    return [
        f"collector.total_frames={frames}",
        f"buffer.size={min(frames, 1_000_000)}",
        f"eval.interval_frames={frames}",
        "eval.episodes=200",
        f"checkpoint.interval_frames={frames}",
        "logger=none",
        "progress_bar=false",
    ]


def random_policy_reward(cfg: DictConfig) -> float:
    """The evaluation reward of uniformly random actions on a run's evaluation worlds."""
    eval_env = builders.build_env(cfg, seed=cfg.seed + 10_000, num_envs=cfg.eval.episodes)
    action_spec = eval_env.full_action_spec

    def random_policy(td):
        return td.update(action_spec.rand())

    groups = dict.fromkeys(groups_of(eval_env), {})
    return evaluate(eval_env, random_policy, groups, cfg.env.max_steps)["episode_reward"]
