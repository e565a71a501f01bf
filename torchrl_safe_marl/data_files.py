"""Data-only files: written atomically, read without running anything.

Checkpoints (:mod:`torchrl_safe_marl.training.checkpoint`) and the learned constraint
model's ``constraint_model.pt`` (:mod:`torchrl_safe_marl.safety.constraint_model`) are
files of plain data, written by ``torch.save``: tensors, numbers, strings, ``None`` and
plain containers (dicts, lists, tuples) and nothing else. :func:`read_data` reads one
with ``torch.load(weights_only=True)``, whose unpickler builds no other object and calls
no function: a file that holds one (a pickled ``os.system`` call, say) is refused with
one line naming the file, as is a missing, empty, truncated, corrupted or foreign file
(:class:`CheckpointError`). :func:`save_data` writes one to a temporary file in its
directory, then renames it over the target, so that a failed write (a full disk) never
leaves a truncated file and the file it replaces stays as it was; a failure is one line
naming the file, the cause and, where the disk may be full, the free space.

This module sits at the package's root, below every layer (``envs`` → ``modules``,
``objectives`` → ``safety`` → ``algorithms`` → ``training``), and imports nothing of
the package: files are no concern of the envs, and the safety layer, which saves and
loads its constraint model, must not reach up into ``training`` for them.
"""

from __future__ import annotations

import contextlib
import errno
import os
import pickle
import re
import shutil
import zipfile
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "CheckpointError",
    "MissingCheckpoint",
    "check_data",
    "read_data",
    "replace_atomically",
    "save_data",
    "write_failure",
]

DATA = (
    "tensors, numbers, strings and plain containers (dicts, lists, tuples); "
    "nothing in the file was run"
)


class CheckpointError(Exception):
    """A checkpoint (or another data file) that cannot be read or written: one line,
    naming the file and what is wrong with it."""


class MissingCheckpoint(CheckpointError, FileNotFoundError):
    """No checkpoint where one was given."""


# ------------------------------------------------------------------------ plain data

_LEAVES = (torch.Tensor, str, bytes, int, float, bool, type(None), torch.dtype, torch.device)


def check_data(value: Any, where: str = "") -> None:
    """Raise ``TypeError`` naming the first entry of ``value`` that is not plain data.

    Plain data: tensors, numbers, strings, bytes, ``None``, dtypes and devices, in dicts
    (with string or number keys), lists, tuples and ``torch.Size``.

    Examples:
        >>> check_data({"weights": torch.zeros(2), "steps": [1, 2.0, None]})
        >>> check_data({"path": Path(".")})
        Traceback (most recent call last):
        ...
        TypeError: path is a pathlib.PosixPath
    """
    if isinstance(value, _LEAVES):
        return
    if type(value) in (dict, OrderedDict):
        for key, item in value.items():
            if not isinstance(key, str | int):
                raise TypeError(f"{where or 'the state'} has a key of type {type(key).__name__}")
            check_data(item, f"{where}.{key}" if where else str(key))
        return
    if type(value) in (list, tuple, torch.Size):
        for index, item in enumerate(value):
            check_data(item, f"{where}[{index}]")
        return
    raise TypeError(f"{where or 'the state'} is a {type(value).__module__}.{type(value).__name__}")


# ---------------------------------------------------------------------------- writes


def _size(nbytes: int) -> str:
    """``nbytes`` for a reader: GB, MB, or bytes below a megabyte."""
    if nbytes >= 1e9:
        return f"{nbytes / 1e9:,.1f} GB"
    if nbytes >= 1e6:
        return f"{nbytes / 1e6:,.0f} MB"
    return f"{nbytes:,} bytes"


def _remove(path: Path) -> None:
    with contextlib.suppress(OSError):
        path.unlink()


def _fsync(path: Path) -> None:
    with open(path, "rb") as file:
        os.fsync(file.fileno())


def _free_space(directory: Path) -> str:
    """``"; <free> free in <directory>"``, or nothing when the disk cannot be asked."""
    try:
        return f"; {_size(shutil.disk_usage(directory).free)} free in {directory}"
    except OSError:
        return ""


def write_failure(path: Path, error: OSError | RuntimeError, what: str) -> CheckpointError:
    """One line naming ``path``, the cause and, where the disk may be full, its free space.

    ``torch.save`` reports a write that stopped short (a full disk) as a ``RuntimeError``
    of its zip writer (``[enforce fail at inline_container.cc:…] . unexpected pos …``)
    with no errno, so such a failure names the free space too.
    """
    if isinstance(error, OSError):
        reason = error.strerror or str(error) or type(error).__name__
        disk_full = error.errno in (errno.ENOSPC, errno.EDQUOT)
    else:
        first = next((line.strip() for line in str(error).splitlines() if line.strip()), "")
        first = re.sub(r"^\[enforce fail at [^\]]*\]\s*\.?\s*", "", first)
        reason = f"the write stopped short ({first[:200] or type(error).__name__})"
        disk_full = True
    free = _free_space(path.parent) if disk_full else ""
    return CheckpointError(f"cannot write the {what} {path}: {reason}{free}")


def replace_atomically(path: Path, write: Callable[[Path], None], what: str = "file") -> None:
    """``write(tmp)`` to ``path.tmp`` beside ``path``, flush it to disk, rename it to ``path``.

    Args:
        path: the file written (replaced whole, or left as it was).
        write: writes the content to the path it is given.
        what: the file's kind, for the error (``"checkpoint"``).

    Raises:
        CheckpointError: when the file cannot be written (``OSError``, or the
            ``RuntimeError`` of ``torch.save``'s writer): one line naming the file, the
            cause and, for a full disk, the free space; the temporary file is removed and
            ``path`` stays as it was.
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        write(tmp)
        _fsync(tmp)
        os.replace(tmp, path)
    except (OSError, RuntimeError) as error:
        _remove(tmp)
        raise write_failure(path, error, what) from error
    except BaseException:
        _remove(tmp)
        raise


def save_data(path: str | Path, content: Any, what: str = "file") -> None:
    """``torch.save(content, path)``, atomically (:func:`replace_atomically`).

    Raises:
        CheckpointError: when ``content`` holds anything but plain data (nothing is
            written), or when the file cannot be written (see :func:`replace_atomically`).

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as directory:
        ...     save_data(Path(directory) / "x.pt", {"x": torch.ones(2)})
        ...     read_data(Path(directory) / "x.pt", "file")["x"]
        tensor([1., 1.])
    """
    try:
        check_data(content)
    except TypeError as error:
        raise CheckpointError(
            f"refusing to write a {what} that is not data only: {error}"
        ) from None
    replace_atomically(Path(path), lambda tmp: torch.save(content, tmp), what)


# ----------------------------------------------------------------------------- reads


def read_data(path: str | Path, what: str = "checkpoint") -> Any:
    """The content of a file written by ``torch.save`` that holds plain data only.

    Read with ``torch.load(weights_only=True)``: no object but tensors, numbers,
    strings and containers is built and no function is called.

    Raises:
        MissingCheckpoint: there is no file at ``path``.
        CheckpointError: the file is empty, truncated, corrupted, not a PyTorch file, or
            holds anything but plain data; one line naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingCheckpoint(f"no {what} at {path}")

    def refuse(reason: str) -> CheckpointError:
        return CheckpointError(f"{path} is not a usable {what}: {reason}")

    try:
        size = path.stat().st_size
        if size == 0:
            raise refuse("the file is empty")
        if not zipfile.is_zipfile(path):
            raise refuse(
                f"not a PyTorch file ({size:,} bytes without the zip archive torch.save "
                "writes): truncated, corrupted or another kind of file"
            )
        content = torch.load(path, map_location="cpu", weights_only=True)
    except CheckpointError:
        raise
    except pickle.UnpicklingError as error:
        cause = str(error.__context__ or error)
        found = re.search(r"GLOBAL (\S+)", cause)
        held = f"a Python object ({found.group(1)})" if found else "content other than data"
        raise refuse(f"it holds {held}; a {what} may hold only {DATA}") from None
    except OSError as error:
        raise refuse(error.strerror or str(error)) from None
    except (RuntimeError, EOFError, ValueError, KeyError, IndexError, TypeError) as error:
        first = next((line for line in str(error).splitlines() if line.strip()), "")
        raise refuse(f"truncated or corrupted ({first[:200] or type(error).__name__})") from None
    try:
        check_data(content)
    except TypeError as error:
        raise refuse(f"{error}; a {what} may hold only {DATA}") from None
    return content
