"""Checkpoints: data only, written atomically, read without running anything.

A checkpoint holds tensors, numbers, strings, ``None`` and plain containers (dicts,
lists, tuples) and nothing else: the networks', optimisers' and exploration modules'
state dicts, the counters, the resolved config as YAML text, the random-number states
as tensors and numbers (:func:`rng_state`), the envs' episodes in progress and, with
``checkpoint.buffer=true``, the replay buffer's storage. :func:`save_checkpoint` refuses
anything else before writing (:func:`check_data`), and :func:`load_checkpoint` reads with
``torch.load(weights_only=True)``, whose unpickler builds no other object and calls no
function: a file that holds one (a pickled ``os.system`` call, say) is refused with one
line naming the file, as is a truncated, corrupted or foreign file
(:class:`CheckpointError`). Reading and writing such files is
:mod:`torchrl_safe_marl.data_files`' (the learned constraint model's
``constraint_model.pt`` is one too); this module holds the checkpoint's format.

A checkpoint is written to a temporary file in its directory and then renamed, so an
interrupted or failed save (a full disk, reported in one line naming the file and the
free space) never leaves a truncated checkpoint and the previous one stays as it was; each save gets its own name
(``checkpoint_<frames>.pt``), so no earlier checkpoint is overwritten; ``last.pt`` is the
newest (a hard link to it where the file system has them, else a copy), replaced
atomically too.
"""

from __future__ import annotations

import contextlib
import os
import random
import re
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchrl_safe_marl.data_files import (
    CheckpointError,
    check_data,
    read_data,
    replace_atomically,
    write_failure,
)

__all__ = [
    "load_checkpoint",
    "newest_checkpoint",
    "resolve_checkpoint",
    "rng_state",
    "save_checkpoint",
    "set_rng_state",
    "to_data",
    "to_numpy",
]

CHECKPOINT_VERSION = 2
# version 1: the networks, optimisers, exploration state, counters and config;
# version 2 adds the run's state for an exact resume ("run") and optionally "buffer"
READABLE_VERSIONS = (1, 2)
CHECKPOINT_PATTERN = re.compile(r"checkpoint_(\d+)\.pt")


def to_data(value: Any) -> Any:
    """``value`` with numpy arrays as tensors and numpy scalars as Python numbers."""
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.array(value))  # a contiguous copy
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {key: to_data(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(to_data(item) for item in value)
    return value


def to_numpy(value: Any) -> Any:
    """The inverse of :func:`to_data`: tensors as numpy arrays."""
    if isinstance(value, torch.Tensor):
        return value.numpy().copy()
    if isinstance(value, Mapping):
        return {key: to_numpy(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(to_numpy(item) for item in value)
    return value


def rng_state() -> dict[str, Any]:
    """The process's random-number states (torch, CUDA, numpy's global, Python's) as data."""
    version, internal, gauss_next = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": to_data(np.random.get_state(legacy=False)),
        "python": {
            "version": version,
            "internal": torch.tensor(internal, dtype=torch.int64),
            "gauss_next": gauss_next,
        },
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore what :func:`rng_state` returned."""
    torch.set_rng_state(state["torch"])
    np.random.set_state(to_numpy(state["numpy"]))
    python = state["python"]
    random.setstate(
        (python["version"], tuple(int(x) for x in python["internal"]), python["gauss_next"])
    )
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# ---------------------------------------------------------------------------- files


def save_checkpoint(directory: Path, frames: int, state: dict[str, Any]) -> Path:
    """Write ``state`` as ``directory/checkpoint_<frames>.pt`` and ``last.pt``.

    Raises:
        CheckpointError: when ``state`` holds anything but plain data (before writing),
            or when the file cannot be written (a full disk, a directory that cannot be
            created or written), naming the file and the cause; the temporary file is
            removed and the previous checkpoint stays as it was.
    """
    state = {"version": CHECKPOINT_VERSION, **state}
    try:
        check_data(state)
    except TypeError as error:
        raise CheckpointError(
            f"refusing to write a checkpoint that is not data only: {error}"
        ) from None
    directory = Path(directory)
    path = directory / f"checkpoint_{frames:09d}.pt"
    last = directory / "last.pt"
    previous = newest_checkpoint(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise _kept(write_failure(path, error, "checkpoint"), previous) from error
    try:
        replace_atomically(path, lambda tmp: torch.save(state, tmp), "checkpoint")
    except CheckpointError as error:
        raise _kept(error, previous) from error.__cause__
    try:
        replace_atomically(last, lambda tmp: _link_or_copy(path, tmp), "checkpoint")
    except CheckpointError as error:  # the new checkpoint is whole; last.pt is the previous one
        raise _kept(error, path) from error.__cause__
    return path


def _kept(error: CheckpointError, previous: Path | None) -> CheckpointError:
    """``error`` saying which checkpoint a failed save left intact."""
    kept = (
        f"; the previous checkpoint {previous} is intact"
        if previous is not None
        else "; no earlier checkpoint of this run"
    )
    return CheckpointError(f"{error}{kept}")


def _link_or_copy(source: Path, target: Path) -> None:
    with contextlib.suppress(OSError):
        target.unlink()
    try:
        os.link(source, target)
    except OSError:
        shutil.copyfile(source, target)


def newest_checkpoint(directory: Path | str) -> Path | None:
    """The checkpoint of the most frames in ``directory`` (a run's ``checkpoints``)."""
    directory = Path(directory)
    if not directory.is_dir():
        return None
    found = [
        (int(match.group(1)), path)
        for path in directory.iterdir()
        if (match := CHECKPOINT_PATTERN.fullmatch(path.name)) and path.is_file()
    ]
    return max(found)[1] if found else None


def resolve_checkpoint(path: str | Path) -> Path:
    """``path`` itself, or for a run directory its ``checkpoints/last.pt``."""
    path = Path(path)
    if path.is_dir():
        path = (
            path / "checkpoints" / "last.pt"
            if (path / "checkpoints").is_dir()
            else path / "last.pt"
        )
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` (or a run directory's newest).

    Raises:
        MissingCheckpoint: naming the path when it does not exist.
        CheckpointError: when the file is not one of our checkpoints (see
            :func:`read_data`), or lacks what every checkpoint holds.
    """
    path = resolve_checkpoint(path)
    state = read_data(path)
    if not isinstance(state, dict) or state.get("version") not in READABLE_VERSIONS:
        found = state.get("version") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(
            f"{path} is not a torchrl_safe_marl checkpoint (versions {list(READABLE_VERSIONS)}; "
            f"found {found!r})"
        )
    problems = []
    if not isinstance(state.get("config"), str):
        problems.append("no config")
    counters = state.get("counters")
    if not (isinstance(counters, dict) and isinstance(counters.get("frames"), int)):
        problems.append("no frame counter")
    for key in ("policy", "loss", "optimizers"):
        if not isinstance(state.get(key), dict):
            problems.append(f"no {key}")
    if problems:
        raise CheckpointError(f"{path} is an incomplete checkpoint: {', '.join(problems)}")
    return state
