"""The replay storage: its size in bytes, checked before it is allocated; memory or memmap."""

from __future__ import annotations

import gc
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from app_config import CONF, compose_config
from tensordict import TensorDict
from test_train_app import TINY
from torchrl.data import LazyMemmapStorage, LazyTensorStorage

from torchrl_safe_marl.algorithms import MADDPG, maddpg
from torchrl_safe_marl.envs.groups import groups_of
from torchrl_safe_marl.errors import ConfigError
from torchrl_safe_marl.train import train
from torchrl_safe_marl.training import builders, replay

pytestmark = pytest.mark.usefixtures("single_thread")


def _keys(env) -> list:
    """What MADDPG stores of a frame of ``env``."""
    return MADDPG.replay_keys(groups_of(env))


def _filled_buffer(overrides: list[str], frames: int = 60):
    """A replay buffer of the run that ``overrides`` configure, holding ``frames`` frames."""
    cfg = compose_config(["env.num_envs=4", f"buffer.size={frames}", *overrides])
    env = builders.build_env(cfg, seed=0)
    buffer = builders.build_replay_buffer(cfg, env, _keys(env))
    with torch.no_grad():
        episodes = env.rollout(frames // 4, break_when_any_done=False)  # [4, frames / 4]
    buffer.extend(MADDPG(cfg, env).process_batch(episodes))
    assert len(buffer) == frames
    return env, buffer


def _allocated_bytes(buffer) -> int:
    """Bytes of every tensor the storage allocated (its capacity of frames)."""
    return sum(
        tensor.numel() * tensor.element_size()
        for tensor in buffer.storage._storage.values(True, True)
    )


@pytest.mark.parametrize(
    "overrides",
    [[], ["env.n_agents=5", "critic=knn", "critic.k=2"], ["env=obstacles"], ["safety=layer"]],
)
def test_bytes_per_frame_estimate_equals_the_bytes_of_a_filled_storage(overrides):
    env, buffer = _filled_buffer(overrides)
    estimate = replay.frame_bytes(env, _keys(env))
    assert _allocated_bytes(buffer) == estimate * buffer.storage.max_size


def test_bytes_per_frame_counts_the_next_entries():
    env = builders.build_env(compose_config(["env.num_envs=2"]), seed=0)
    keys = _keys(env)
    without_next = [key for key in keys if key[0] != "next"]
    observation = env.observation_spec["agents", "observation"].shape[-1]
    position = env.observation_spec["agents", "position"].shape[-1]
    next_bytes = replay.frame_bytes(env, keys) - replay.frame_bytes(env, without_next)
    # x' observation and position (float32), the reward (float32), done and terminated
    # per agent and at the root (bool)
    assert next_bytes == 3 * (observation + position + 1) * 4 + 3 * 2 + 2


def test_oversized_buffer_fails_naming_buffer_size_before_any_allocation(monkeypatch, tmp_path):
    memory = 8 * 10**6
    monkeypatch.setattr(replay, "available_memory", lambda device="cpu": memory)
    allocations, networks = [], []
    monkeypatch.setattr(LazyTensorStorage, "_init", lambda self, data: allocations.append(data))
    monkeypatch.setattr(maddpg, "make_actor", lambda *args, **kwargs: networks.append(args))
    cfg = compose_config([*TINY, "buffer.size=1000000"], tmp_path)
    env = builders.build_env(cfg, seed=0)
    bytes_per_frame = replay.frame_bytes(env, _keys(env))
    largest = int(memory * replay.USABLE_FRACTION) // bytes_per_frame
    expected = (
        f"buffer.size=1000000 needs {bytes_per_frame * 1e6 / 1e9:.2g} GB of memory for the "
        f"replay storage ({bytes_per_frame:,} bytes per stored frame), more than 80% of the "
        f"0.008 GB available; the largest buffer.size that fits is {largest}: lower "
        "buffer.size or set buffer.storage=memmap"
    )
    with pytest.raises(ConfigError, match=re.escape(expected)):
        train(cfg)
    assert allocations == []  # no storage allocated
    assert networks == []  # nothing built after the env


def test_buffer_that_fits_passes_the_check(monkeypatch):
    cfg = compose_config(["buffer.size=1000"])
    env = builders.build_env(cfg, seed=0)
    bytes_per_frame = replay.frame_bytes(env, _keys(env))
    room = int(1000 * bytes_per_frame / replay.USABLE_FRACTION) + 1
    monkeypatch.setattr(replay, "available_memory", lambda device="cpu": room)
    assert builders.build_replay_buffer(cfg, env, _keys(env)).storage.max_size == 1000
    monkeypatch.setattr(replay, "available_memory", lambda device="cpu": room - 2)
    with pytest.raises(ConfigError, match="largest buffer.size that fits is 999"):
        builders.build_replay_buffer(cfg, env, _keys(env))


def test_oversized_memmap_buffer_fails_on_the_free_disk_of_its_scratch_dir(monkeypatch, tmp_path):
    monkeypatch.setattr(replay, "available_memory", lambda device="cpu": 10**15)
    monkeypatch.setattr(replay, "free_disk", lambda path: 2**20)
    cfg = compose_config([*TINY, "buffer.size=1000000", "buffer.storage=memmap"], tmp_path)
    with pytest.raises(ConfigError, match=r"buffer\.size=1000000 needs .* GB of disk") as error:
        train(cfg)
    assert f"free in buffer.scratch_dir={tmp_path / 'buffer'}" in str(error.value)
    assert not (tmp_path / "buffer").exists()


@pytest.mark.parametrize(
    ("storage", "error"),
    [
        ("memory", RuntimeError("DefaultCPUAllocator: can't allocate memory: you tried to\n...")),
        ("memory", MemoryError()),
        ("memmap", OSError(28, "No space left on device")),
    ],
)
def test_failed_allocation_is_the_same_one_line_config_error(storage, error, monkeypatch, tmp_path):
    base = LazyTensorStorage if storage == "memory" else LazyMemmapStorage

    def fail(self, data):
        raise error

    monkeypatch.setattr(base, "_init_standard", fail)
    cfg = compose_config([*TINY, f"buffer.storage={storage}"], tmp_path)
    with pytest.raises(ConfigError) as raised:
        train(cfg)
    message = str(raised.value)
    assert message.startswith(
        f"buffer.size=1000: allocating the replay storage (buffer.storage={storage}, "
    )
    assert "bytes per stored frame) failed: " in message
    assert "\n" not in message
    assert raised.value.__cause__ is error


def test_error_once_the_storage_is_allocated_is_not_reported_as_its_allocation():
    storage = replay.build_storage(10, "memory")
    storage.set(range(2), TensorDict({"x": torch.zeros(2, 3)}, batch_size=[2]))
    assert storage.initialized
    allocated = replay.reporting_failed_allocation(storage, TensorDict({"x": torch.zeros(3)}))
    with pytest.raises(RuntimeError, match="not an allocation"), allocated:
        raise RuntimeError("not an allocation")


def test_unknown_buffer_storage_fails_naming_the_key_and_the_choices(tmp_path):
    with pytest.raises(
        ConfigError,
        match=re.escape("buffer.storage='disk' is unknown; known: ['memory', 'memmap']"),
    ):
        train(compose_config([*TINY, "buffer.storage=disk"], tmp_path))


def test_memmap_scratch_dir_must_be_new_or_empty(tmp_path):
    (tmp_path / "buffer").mkdir()
    (tmp_path / "buffer" / "notes.txt").write_text("kept")
    with pytest.raises(ConfigError, match="buffer.scratch_dir=.* must be a new or empty directory"):
        train(compose_config([*TINY, "buffer.storage=memmap"], tmp_path))
    assert (tmp_path / "buffer" / "notes.txt").read_text() == "kept"


def test_memmap_buffer_trains_with_its_files_in_the_scratch_dir(monkeypatch, tmp_path):
    buffers = []

    def build_and_keep(cfg, env=None, keys=None):
        buffers.append(build_replay_buffer(cfg, env, keys))
        return buffers[-1]

    build_replay_buffer = builders.build_replay_buffer
    monkeypatch.setattr(builders, "build_replay_buffer", build_and_keep)
    stats = train(compose_config([*TINY, "buffer.storage=memmap"], tmp_path))
    assert torch.isfinite(torch.tensor(stats["episode_reward"]))
    (buffer,) = buffers
    assert isinstance(buffer.storage, LazyMemmapStorage)
    assert len(buffer) == 400  # every collected frame
    scratch_dir = tmp_path / "buffer"
    files = {Path(t.filename) for t in buffer.storage._storage.values(True, True)}
    assert files and all(scratch_dir in path.parents and path.is_file() for path in files)
    sample = buffer.sample()
    assert sample.batch_size == (32,)
    del buffer, buffers[:], sample
    gc.collect()
    assert not scratch_dir.exists()  # removed with the storage


def test_command_line_oversized_buffer_is_one_line_naming_buffer_size(tmp_path):
    command = [sys.executable, "-m", "torchrl_safe_marl.train", "env.n_agents=50", "critic=knn"]
    command += ["critic.k=3", "buffer.size=100_000_000", f"hydra.run.dir={tmp_path}"]
    result = subprocess.run(command, capture_output=True, text=True, cwd=CONF.parent, check=False)
    assert result.returncode == 1
    (line,) = [line for line in result.stderr.splitlines() if line.startswith("config error:")]
    assert re.match(
        r"config error: buffer\.size=100000000 needs [\d,.]+ GB of memory for the replay storage "
        r"\([\d,]+ bytes per stored frame\), .* the largest buffer\.size that fits is \d+: "
        r".*buffer\.storage=memmap",
        line,
    )
    assert "Traceback" not in result.stderr
