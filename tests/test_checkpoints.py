"""Checkpoints as data: refused content runs nothing, bad files fail in one line, writes are
atomic, and a resumed run goes on exactly as the uninterrupted one."""

from __future__ import annotations

import errno
import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from app_config import CONF, TINY_RUN, compose_config, steps_of

from torchrl_safe_marl import evaluate, report
from torchrl_safe_marl import train as train_app
from torchrl_safe_marl.data_files import CheckpointError
from torchrl_safe_marl.envs import ParticleEnv
from torchrl_safe_marl.errors import ConfigError
from torchrl_safe_marl.safety import LearnedConstraintModel
from torchrl_safe_marl.train import train
from torchrl_safe_marl.training import builders, checkpoint
from torchrl_safe_marl.training.checkpoint import load_checkpoint, save_checkpoint
from torchrl_safe_marl.training.experiment import Callback, Experiment
from torchrl_safe_marl.training.interruption import Interrupted, StopSignals
from torchrl_safe_marl.training.progress import ProgressBar

# evaluations every round, checkpoints every three, the replay buffer in them
EXACT = [
    *TINY_RUN,
    "collector.total_frames=600",
    "eval.interval_frames=100",
    "checkpoint.interval_frames=300",
    "checkpoint.buffer=true",
    "logger=none",
]


class Evil:
    """Pickles as a call of ``os.system`` that would create ``marker``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _minimal_state() -> dict:
    return {
        "loss": {"w": torch.ones(2)},
        "policy": {"w": torch.ones(2)},
        "optimizers": {},
        "counters": {"frames": 100, "updates": 0},
        "config": "seed: 0\n",
    }


class Curve(Callback):
    """The evaluation curve of a run: (frames, reward) at each evaluation."""

    def __init__(self) -> None:
        self.points: list[tuple[int, float]] = []

    def on_evaluation_end(self, experiment, stats) -> None:
        self.points.append((experiment.counters["frames"], stats["episode_reward"]))


class Killed(Exception):
    """Stands for SIGKILL: nothing of the process survives but what it wrote."""


class KillAt(Callback):
    def __init__(self, frames: int) -> None:
        self.frames = frames

    def on_round_end(self, experiment, batch, stats) -> None:
        if experiment.counters["frames"] == self.frames:
            raise Killed


class SignalAt(Callback):
    """Sends this process ``signum`` at the end of the round reaching ``frames``."""

    def __init__(self, frames: int, signum: int) -> None:
        self.frames, self.signum = frames, signum

    def on_round_end(self, experiment, batch, stats) -> None:
        if experiment.counters["frames"] == self.frames:
            os.kill(os.getpid(), self.signum)


@pytest.fixture(scope="module")
def uninterrupted_run(tmp_path_factory) -> tuple[list[tuple[int, float]], Path]:
    """The evaluation curve and the run directory of the run the resumed ones must equal."""
    curve, run_dir = Curve(), tmp_path_factory.mktemp("uninterrupted")
    Experiment(compose_config(EXACT, run_dir), [curve]).run()
    return curve.points, run_dir


@pytest.fixture
def uninterrupted(uninterrupted_run) -> list[tuple[int, float]]:
    return uninterrupted_run[0]


# ------------------------------------------------------------------ refused content


@pytest.mark.parametrize("loader", ["load_checkpoint", "evaluate", "resume", "constraint_model"])
def test_malicious_file_is_refused_and_nothing_in_it_runs(loader, tmp_path) -> None:
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save({"version": 2, **_minimal_state(), "policy": Evil(marker)}, evil)
    with pytest.raises((CheckpointError, SystemExit)) as raised:
        if loader == "load_checkpoint":
            load_checkpoint(evil)
        elif loader == "evaluate":
            evaluate.main([f"checkpoint={evil}"])
        elif loader == "resume":
            train(compose_config([*EXACT, f"resume={evil}"], tmp_path))
        else:
            LearnedConstraintModel.load(evil)
    message = str(raised.value)
    assert str(evil) in message and "posix.system" in message and "\n" not in message
    assert "nothing in the file was run" in message
    assert not marker.exists()


def _truncated(path: Path) -> None:
    save_checkpoint(path.parent, 100, _minimal_state())
    data = (path.parent / "checkpoint_000000100.pt").read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _foreign_zip(path: Path) -> None:
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("notes.txt", "not a checkpoint")


@pytest.mark.parametrize(
    ("make", "reason"),
    [
        (_truncated, "not a PyTorch file"),
        (lambda path: path.write_text("garbage\n"), "not a PyTorch file"),
        (lambda path: path.write_bytes(b""), "the file is empty"),
        (_foreign_zip, "truncated or corrupted"),
        (lambda path: torch.save(torch.zeros(3), path), "not a torchrl_safe_marl checkpoint"),
        (lambda path: torch.save({"version": 2}, path), "incomplete checkpoint"),
    ],
    ids=["truncated", "garbage", "empty", "foreign zip", "a tensor", "no content"],
)
def test_bad_file_is_one_line_naming_it(make, reason, tmp_path) -> None:
    path = tmp_path / "bad.pt"
    make(path)
    with pytest.raises(CheckpointError) as raised:
        load_checkpoint(path)
    message = str(raised.value)
    assert message.startswith(str(path)) and reason in message and "\n" not in message


def test_command_line_truncated_checkpoint_is_one_line(tmp_path, monkeypatch, capsys) -> None:
    bad = tmp_path / "bad.pt"
    _truncated(bad)
    argv = ["train", f"resume={bad}", f"hydra.run.dir={tmp_path / 'run'}", "progress_bar=false"]
    monkeypatch.setattr(sys, "argv", argv)
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    with pytest.raises(SystemExit) as raised:
        train_app.main()
    assert str(raised.value) == (
        f"checkpoint error: {bad} is not a usable checkpoint: not a PyTorch file "
        f"({bad.stat().st_size:,} bytes without the zip archive torch.save writes): "
        "truncated, corrupted or another kind of file"
    )


def test_state_that_is_not_data_is_not_written(tmp_path) -> None:
    with pytest.raises(CheckpointError, match=r"counters\.frames is a pathlib"):
        save_checkpoint(tmp_path, 0, {**_minimal_state(), "counters": {"frames": tmp_path}})
    assert not any(tmp_path.iterdir())


# --------------------------------------------------------------------------- writes


def test_full_disk_keeps_the_previous_checkpoint(tmp_path, monkeypatch) -> None:
    first = save_checkpoint(tmp_path, 100, _minimal_state())

    def fill_the_disk(state, path):
        Path(path).write_bytes(b"PK\x03\x04 partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(checkpoint.torch, "save", fill_the_disk)
    with pytest.raises(CheckpointError) as raised:
        save_checkpoint(tmp_path, 200, _minimal_state())
    message = str(raised.value)
    assert message.startswith(f"cannot write the checkpoint {tmp_path / 'checkpoint_000000200.pt'}")
    assert "No space left on device" in message and "\n" not in message
    assert message.endswith(f"the previous checkpoint {first} is intact")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint_000000100.pt", "last.pt"]
    assert load_checkpoint(tmp_path / "last.pt")["counters"]["frames"] == 100


def test_full_disk_in_torch_save_is_one_line_naming_the_directory_and_free_space(
    tmp_path, monkeypatch
) -> None:
    first = save_checkpoint(tmp_path, 100, _minimal_state())

    def stop_short(state, path):  # what torch's zip writer raises on ENOSPC
        Path(path).write_bytes(b"PK\x03\x04 partial")
        raise RuntimeError("[enforce fail at inline_container.cc:626] . unexpected pos 123 vs 456")

    monkeypatch.setattr(checkpoint.torch, "save", stop_short)
    monkeypatch.setattr(
        shutil, "disk_usage", lambda path: shutil._ntuple_diskusage(10**9, 10**9 - 4096, 4096)
    )
    with pytest.raises(CheckpointError) as raised:
        save_checkpoint(tmp_path, 200, _minimal_state())
    message = str(raised.value)
    assert "\n" not in message
    assert message.startswith(f"cannot write the checkpoint {tmp_path / 'checkpoint_000000200.pt'}")
    assert "unexpected pos 123 vs 456" in message
    assert f"4,096 bytes free in {tmp_path}" in message
    assert message.endswith(f"the previous checkpoint {first} is intact")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint_000000100.pt", "last.pt"]
    monkeypatch.undo()
    assert load_checkpoint(tmp_path / "last.pt")["counters"]["frames"] == 100
    assert load_checkpoint(first)["counters"]["frames"] == 100


def test_command_line_full_disk_ends_the_run_in_one_line(tmp_path, monkeypatch) -> None:
    run_dir = tmp_path / "run"
    saved = torch.save

    def full_disk(state, path, *args, **kwargs):
        if Path(path).name.startswith("checkpoint_"):
            raise RuntimeError("[enforce fail at inline_container.cc:626] . unexpected pos 1 vs 2")
        saved(state, path, *args, **kwargs)

    monkeypatch.setattr(checkpoint.torch, "save", full_disk)
    monkeypatch.setattr(
        shutil, "disk_usage", lambda path: shutil._ntuple_diskusage(10**9, 10**9 - 512, 512)
    )
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    argv = ["train", *TINY_RUN, "collector.total_frames=200", f"hydra.run.dir={run_dir}"]
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as raised:
        train_app.main()
    message = str(raised.value)
    assert message.startswith(
        f"checkpoint error: cannot write the checkpoint {run_dir / 'checkpoints'}"
    )
    assert f"512 bytes free in {run_dir / 'checkpoints'}" in message and "\n" not in message
    assert list((run_dir / "checkpoints").iterdir()) == []  # no temporary file left


def test_run_dir_that_cannot_be_created_or_written_is_one_line(tmp_path, monkeypatch) -> None:
    (tmp_path / "file").write_text("")
    with pytest.raises(ConfigError, match=r"run_dir=.*file/run cannot be created: .*file is not a"):
        train(compose_config(["progress_bar=false"], tmp_path / "file" / "run"))

    def refuse(*args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr("tempfile.TemporaryFile", refuse)
    with pytest.raises(ConfigError, match=r"run_dir=.* cannot be written: Permission denied$"):
        train(compose_config(["progress_bar=false"], tmp_path))
    with pytest.raises(
        ConfigError, match=r"run_dir=.*/new/run cannot be created: Permission denied$"
    ):
        train(compose_config(["progress_bar=false"], tmp_path / "new" / "run"))
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize(
    ("target", "expected"),
    [
        ("build_env", r"out of memory while building the evaluation env \(eval\.episodes=4, "),
        ("update", r"out of memory while training \(collector\.frames_per_batch=100, "),
    ],
)
def test_failed_allocation_is_one_line_naming_the_sizes(target, expected, tmp_path, monkeypatch):
    def fail(*args, **kwargs):
        raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 60.00 GiB\n...")

    if target == "build_env":
        monkeypatch.setattr(builders, "build_env", fail)
    else:
        monkeypatch.setattr("torchrl_safe_marl.algorithms.MADDPG.update", fail)
    overrides = [o for o in EXACT if not o.startswith("collector.total_frames")]
    with pytest.raises(ConfigError, match=expected) as raised:
        train(compose_config([*overrides, "collector.total_frames=300"], tmp_path))
    assert "\n" not in str(raised.value)


# ----------------------------------------------------------------------- exact resume


def test_env_state_round_trips_for_every_scenario_with_episode_state() -> None:
    for scenario in ("navigation", "formation", "uav", "tag"):
        env = ParticleEnv(scenario, num_envs=3, seed=1)
        simulator = env.simulator
        simulator.reset()
        actions = np.random.default_rng(0).uniform(
            -1, 1, (7, 3, simulator.n_agents, simulator.action_dim)
        )
        for action in actions[:3]:
            simulator.step(action)
        state = simulator.get_state()
        after = [simulator.step(action)[0] for action in actions[3:]]
        simulator.reset(np.array([1]))
        simulator.set_state(state)
        again = [simulator.step(action)[0] for action in actions[3:]]
        np.testing.assert_array_equal(np.stack(after), np.stack(again), err_msg=scenario)


def _assert_same_curve(curve, expected, frames) -> None:
    assert [f for f, _ in curve] == [f for f, _ in expected] == frames
    assert [r for _, r in curve] == pytest.approx([r for _, r in expected], rel=1e-6, abs=1e-6)


def test_sigkilled_run_resumed_from_its_checkpoint_equals_the_uninterrupted_run(
    uninterrupted, tmp_path
) -> None:
    endless = [o for o in EXACT if not o.startswith("collector.total_frames")]
    command = [sys.executable, "-m", "torchrl_safe_marl.train", *endless, "torch_threads=1"]
    command += ["collector.total_frames=100_000_000", f"hydra.run.dir={tmp_path}"]
    process = subprocess.Popen(command, cwd=CONF.parent, stdout=subprocess.DEVNULL)
    written = tmp_path / "checkpoints" / "checkpoint_000000300.pt"
    deadline = time.monotonic() + 120
    while not written.is_file() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    process.kill()  # SIGKILL: nothing but the files written survives
    process.wait(timeout=60)
    assert process.returncode == -signal.SIGKILL
    curve = Curve()
    resume = f"resume={written}"
    Experiment(compose_config([*EXACT, resume], tmp_path / "resumed"), [curve]).run()
    _assert_same_curve(curve.points, uninterrupted[3:], [400, 500, 600])


def test_memmap_buffer_resumes_exactly_in_the_killed_runs_directory(uninterrupted, tmp_path):
    overrides = [*EXACT, "buffer.storage=memmap"]  # refilled in its buffer.scratch_dir
    with pytest.raises(Killed):  # stands for SIGKILL: only the checkpoint at 300 survives
        Experiment(compose_config(overrides, tmp_path), [KillAt(400)]).run()
    (tmp_path / "buffer").mkdir(exist_ok=True)  # the storage's files a SIGKILL leaves behind
    (tmp_path / "buffer" / "meta.json").write_text("{}")
    (tmp_path / "buffer" / "index.memmap").write_bytes(b"\0" * 8)
    curve = Curve()  # as a requeued job resumes: in the same directory
    resumed = Experiment(compose_config([*overrides, "resume=auto"], tmp_path), [curve])
    assert resumed.resumed_from == tmp_path / "checkpoints" / "checkpoint_000000300.pt"
    resumed.run()
    _assert_same_curve(curve.points, uninterrupted[3:], [400, 500, 600])


def test_sigterm_checkpoints_between_intervals_and_resume_auto_goes_on_exactly(
    uninterrupted, tmp_path
) -> None:
    cfg = compose_config([*EXACT, "resume=auto"], tmp_path)  # no checkpoint yet: afresh
    handler = signal.getsignal(signal.SIGTERM)
    with pytest.raises(Interrupted) as raised:
        Experiment(cfg, [SignalAt(400, signal.SIGTERM)]).run()
    stop = raised.value
    assert (stop.signal_name, stop.frames) == ("SIGTERM", 400)
    assert stop.checkpoint == tmp_path / "checkpoints" / "checkpoint_000000400.pt"
    assert signal.getsignal(signal.SIGTERM) is handler  # put back
    curve = Curve()
    Experiment(compose_config([*EXACT, "resume=auto"], tmp_path), [curve]).run()
    _assert_same_curve(curve.points, uninterrupted[4:], [500, 600])


def test_resume_auto_on_a_finished_run_says_so_and_exits_0(tmp_path, monkeypatch, capsys):
    run_dir = tmp_path / "run"
    tiny = [*TINY_RUN, "collector.total_frames=200", "logger=none"]
    train(compose_config(tiny, run_dir))
    before = sorted((run_dir / "checkpoints").iterdir())

    def must_not_build(*args, **kwargs):
        raise AssertionError("a finished run built an Experiment (and would evaluate)")

    monkeypatch.setattr(train_app, "Experiment", must_not_build)
    argv = ["train", *tiny, f"hydra.run.dir={run_dir}", "resume=auto"]
    monkeypatch.setattr(sys, "argv", argv)
    capsys.readouterr()
    train_app.main()  # returns: the process exits with status 0
    newest = run_dir / "checkpoints" / "checkpoint_000000200.pt"
    assert capsys.readouterr().out.strip() == (
        f"resume=auto: the run in {run_dir} has finished ({newest} holds 200 frames of "
        "collector.total_frames=200); nothing to train (a larger collector.total_frames "
        "trains it on)"
    )
    assert sorted((run_dir / "checkpoints").iterdir()) == before


def test_a_version_1_checkpoint_still_resumes(uninterrupted_run, tmp_path) -> None:
    state = load_checkpoint(uninterrupted_run[1] / "checkpoints" / "checkpoint_000000300.pt")
    old = {key: value for key, value in state.items() if key not in ("run", "buffer")}
    torch.save({**old, "version": 1}, tmp_path / "v1.pt")  # what version 1 wrote
    overrides = [o for o in EXACT if not o.startswith("collector.total_frames")]
    resume = [*overrides, "collector.total_frames=400", f"resume={tmp_path / 'v1.pt'}"]
    train(compose_config(resume, tmp_path / "new"))
    assert steps_of(load_checkpoint(tmp_path / "new")["counters"]) == (400, 4 + 2)


def test_command_line_sigterm_writes_a_checkpoint_and_names_the_resume_command(tmp_path):
    run_dir = tmp_path / "run"
    overrides = [
        "collector.total_frames=100_000_000",
        "collector.frames_per_batch=100",
        "collector.init_random_frames=100",
        "env.num_envs=4",
        "buffer.size=1000",
        "buffer.batch_size=32",
        "train.updates_per_batch=1",
        "eval.episodes=2",
        "logger=csv",
        "progress_bar=false",
        "torch_threads=1",
    ]
    command = [sys.executable, "-m", "torchrl_safe_marl.train", *overrides]
    process = subprocess.Popen(
        [*command, f"hydra.run.dir={run_dir}"],
        cwd=CONF.parent,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    rounds = run_dir / "csv" / "scalars" / "train" / "updates.csv"
    deadline = time.monotonic() + 120
    while not rounds.is_file() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 128 + signal.SIGTERM, stderr
    assert "Traceback" not in stderr
    (written,) = sorted((run_dir / "checkpoints").glob("checkpoint_*.pt"))
    frames = load_checkpoint(written)["counters"]["frames"]
    assert f"interrupted by SIGTERM after {frames:,} frames; checkpoint: {written}" in stderr
    resume_line = next(line for line in stderr.splitlines() if line.startswith("resume with: "))
    assert resume_line.endswith(f"hydra.run.dir={run_dir} resume=auto")
    assert " ".join(overrides) in resume_line
    done = [o for o in overrides if not o.startswith("collector.total_frames")]
    cfg = compose_config([*done, f"collector.total_frames={frames + 100}", "resume=auto"], run_dir)
    train(cfg)
    assert load_checkpoint(run_dir)["counters"]["frames"] == frames + 100


# ---------------------------------------------------------------- progress and report


def test_progress_bar_keeps_the_last_finished_episodes_reward() -> None:
    cfg = compose_config(["progress_bar=false"])
    bar = ProgressBar(cfg, 0)
    assert bar.advance(100, {}, {}) == {}  # no episode ended yet: nothing shown, not nan
    assert bar.advance(100, {"episode_reward": -3.0}, {}) == {"train_reward": -3.0}
    shown = bar.advance(100, {"episode_reward": float("nan")}, {"episode_reward": -1.0})
    assert shown == {"train_reward": -3.0, "eval_reward": -1.0}
    assert bar.advance(100, {}, {"episode_reward": -1.0})["train_reward"] == -3.0
    bar.close()


def test_report_reads_a_csv_sweep(tmp_path) -> None:
    tiny = [o for o in EXACT if not o.startswith(("collector.total_frames", "logger"))]
    for seed in (0, 1):
        run_dir = tmp_path / str(seed)
        train(
            compose_config(
                [*tiny, "collector.total_frames=200", "logger=csv", f"seed={seed}"], run_dir
            )
        )
        (run_dir / ".hydra").mkdir()
        (run_dir / ".hydra" / "overrides.yaml").write_text(f"- seed={seed}\n- logger=csv\n")
    # a run resumed in its own directory logs again the frames after its checkpoint
    with (tmp_path / "1" / "csv" / "scalars" / "eval" / "episode_reward.csv").open("a") as file:
        file.write("200,-7.0\n")
    scalars = report.read_scalars(tmp_path / "1")
    steps, rewards = scalars["eval/episode_reward"]
    assert list(steps) == [100, 200] and rewards[-1] == -7.0  # the value logged last
    final_0 = report.read_scalars(tmp_path / "0")["eval/episode_reward"][1][-1]
    table = report.main([str(tmp_path)])
    mean, std = np.mean([final_0, -7.0]), np.std([final_0, -7.0])
    assert f"| default | 2 | {mean:.2f} ± {std:.2f} |" in table
    assert (tmp_path / "eval_episode_reward.png").is_file()


def test_a_signal_delivered_twice_at_once_is_one_request_and_a_later_one_stops_at_once():
    stop = StopSignals()
    stop.install()
    try:
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGTERM)  # the same request, forwarded by a wrapper
        assert stop.name == "SIGTERM"
        time.sleep(StopSignals.REPEAT_AFTER_S + 0.1)
        with pytest.raises(KeyboardInterrupt, match="a second SIGTERM"):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.1)  # the handler runs between bytecodes
    finally:
        stop.restore()
