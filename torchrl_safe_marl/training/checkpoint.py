"""Checkpoints: networks, optimisers, exploration state and counters in one file.

A checkpoint is written to a temporary file and then renamed, so an interrupted
save never leaves a truncated file, and each save gets its own name
(``checkpoint_<frames>.pt``), so no earlier checkpoint is overwritten; ``last.pt``
is a copy of the newest.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import torch

CHECKPOINT_VERSION = 1


def save_checkpoint(directory: Path, frames: int, state: dict[str, Any]) -> Path:
    """Write ``state`` as ``directory/checkpoint_<frames>.pt`` and ``last.pt``."""
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"checkpoint_{frames:09d}.pt"
    tmp = path.with_suffix(".pt.tmp")
    torch.save({"version": CHECKPOINT_VERSION, **state}, tmp)
    os.replace(tmp, path)
    shutil.copyfile(path, directory / "last.pt.tmp")
    os.replace(directory / "last.pt.tmp", directory / "last.pt")
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Raises:
        FileNotFoundError: naming the path when it does not exist.
        ValueError: when the file is not one of our checkpoints.
    """
    path = Path(path)
    if path.is_dir():
        path = (
            path / "checkpoints" / "last.pt"
            if (path / "checkpoints").is_dir()
            else path / "last.pt"
        )
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    state = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(state, dict) or state.get("version") != CHECKPOINT_VERSION:
        raise ValueError(
            f"{path} is not a torchrl_safe_marl checkpoint (version {CHECKPOINT_VERSION})"
        )
    return state
