"""The files of a run and what it allocates: the run directory checked before anything
is written, the checkpoint ``resume`` names (and whether ``resume=auto`` finds the run
finished), a killed run's stale replay files, and failed allocations as one-line config
errors.
"""

from __future__ import annotations

import errno
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from omegaconf import DictConfig

from torchrl_safe_marl.errors import ConfigError
from torchrl_safe_marl.training.checkpoint import CHECKPOINT_PATTERN, newest_checkpoint

# the messages of allocations that failed (torch's CPU and CUDA allocators, mmap)
ALLOCATION_FAILURES = ("can't allocate memory", "out of memory", "cannot allocate memory")


@contextmanager
def allocation_errors(what: str) -> Iterator[None]:
    """Re-raise a failed allocation while doing ``what`` as a one-line :class:`ConfigError`.

    ``what`` names the step and the config keys that size it (``"building the
    evaluation env (eval.episodes=100, env.n_agents=50)"``).
    """
    try:
        yield
    except ConfigError:
        raise
    except (MemoryError, RuntimeError, OSError) as error:
        message = " ".join(str(error).split())
        if isinstance(error, MemoryError):
            failed = True
        elif isinstance(error, OSError):
            failed = error.errno == errno.ENOMEM
        else:
            failed = any(phrase in message.lower() for phrase in ALLOCATION_FAILURES)
        if not failed:
            raise
        raise ConfigError(
            f"out of memory while {what}: {message[:300] or type(error).__name__}; "
            "lower the sizes named"
        ) from error


def writable_run_dir(run_dir: Path) -> Path:
    """``run_dir``, checked: a :class:`ConfigError` naming ``run_dir`` if it is not a
    directory that can be written or, where it does not exist yet, cannot be created.

    Nothing is created here (a run that writes nothing leaves no directory); a
    temporary file without a name tests that the directory, or the nearest existing
    one above it, can be written.
    """
    existing = run_dir
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    what = "cannot be written" if existing == run_dir else "cannot be created"
    try:
        if not existing.is_dir():
            raise NotADirectoryError(errno.ENOTDIR, f"{existing} is not a directory")
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as error:
        reason = error.strerror or str(error)
        raise ConfigError(f"run_dir={run_dir} {what}: {reason}") from error
    return run_dir


def clear_stale_memmap(scratch_dir: Path) -> None:
    """Remove a killed run's memmap replay storage from ``scratch_dir`` before resuming.

    A run killed with SIGKILL leaves its storage's files (``*.memmap`` and ``meta.json``,
    which TorchRL removes at a normal exit); the run that resumes it in the same
    directory needs the directory empty. A directory that holds any other file is left
    alone (the storage then refuses it, naming ``buffer.scratch_dir``).
    """
    if not scratch_dir.is_dir():
        return
    files = [path for path in scratch_dir.rglob("*") if not path.is_dir()]
    if files and all(path.suffix == ".memmap" or path.name == "meta.json" for path in files):
        print(f"removing the replay storage files a killed run left in {scratch_dir}")
        shutil.rmtree(scratch_dir)


def resume_path(cfg: DictConfig) -> Path | None:
    """The checkpoint ``cfg.resume`` names: ``auto`` is the run directory's newest, if any."""
    if not cfg.resume:
        return None
    if str(cfg.resume) == "auto":
        found = newest_checkpoint(Path(cfg.run_dir) / "checkpoints")
        print(
            f"resume=auto: continuing from {found}"
            if found
            else f"resume=auto: no checkpoint in {Path(cfg.run_dir) / 'checkpoints'}, starting afresh"
        )
        return found
    return Path(cfg.resume)


def finished_run(cfg: DictConfig) -> str | None:
    """The line ``resume=auto`` prints for a run that has already finished; ``None`` when
    ``cfg.resume`` is not ``auto`` or the run has more to train.

    A run has finished when its newest checkpoint holds ``collector.total_frames`` frames
    or more. Its frames are in its name (``checkpoint_<frames>.pt``), so nothing is read.
    """
    if str(cfg.resume) != "auto":
        return None
    found = newest_checkpoint(Path(cfg.run_dir) / "checkpoints")
    if found is None:
        return None
    frames = int(CHECKPOINT_PATTERN.fullmatch(found.name).group(1))
    total = int(cfg.collector.total_frames)
    if frames < total:
        return None
    return (
        f"resume=auto: the run in {cfg.run_dir} has finished ({found} holds {frames:,} frames "
        f"of collector.total_frames={total:,}); nothing to train (a larger "
        "collector.total_frames trains it on)"
    )
