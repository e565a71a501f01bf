"""The replay storage of a training run, sized before it is allocated.

A stored frame holds the entries the algorithm's
:meth:`~torchrl_safe_marl.algorithms.Algorithm.replay_keys` names (at ``s`` and under
``"next"``) and the storage index that TorchRL's
:class:`~torchrl.data.TensorDictReplayBuffer` writes beside each frame. Its size in
bytes follows from the env's specs (:func:`frame_bytes`), so that a ``buffer.size``
the machine cannot hold fails in one line naming it (:func:`check_storage_size`)
before anything runs, rather than with a stack trace at the first ``extend``; an
allocation that fails all the same fails in one line too, where the storage is first
written (:func:`reporting_failed_allocation`).

``buffer.storage`` picks where the frames live: ``memory`` (TorchRL's
:class:`~torchrl.data.LazyTensorStorage`, in RAM or on the run's ``device``) or
``memmap`` (:class:`~torchrl.data.LazyMemmapStorage`: memory-mapped files in
``buffer.scratch_dir``, which the page cache keeps in RAM as far as it fits).
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import LazyMemmapStorage, LazyTensorStorage
from torchrl.envs import EnvBase

from torchrl_safe_marl.errors import ConfigError
from torchrl_safe_marl.schema import STORAGES

__all__ = [
    "STORAGES",
    "USABLE_FRACTION",
    "available_memory",
    "build_storage",
    "check_storage_size",
    "frame_bytes",
    "free_disk",
    "reporting_failed_allocation",
]

# The share of the available memory (or free disk) the replay storage may take: the
# rest is for the networks, the envs, the collected batches and the minibatches.
USABLE_FRACTION = 0.8
# The buffer's own entry of each stored frame: its index in the storage.
INDEX_KEY, INDEX_DTYPE = "index", torch.int64


def _gb(nbytes: float) -> str:
    """``nbytes`` in GB (10⁹ bytes), to a tenth or to two significant figures below one."""
    gb = nbytes / 1e9
    return f"{gb:,.1f} GB" if gb >= 1 else f"{gb:.2g} GB"


def _leaf_spec(env: EnvBase, key: NestedKey):
    """The spec of a stored entry; under ``"next"`` it is the spec of the same key."""
    key = unravel_key(key)
    if isinstance(key, tuple) and key[0] == "next":
        key = unravel_key(key[1:])
    for specs in (
        env.full_observation_spec,
        env.full_action_spec,
        env.full_reward_spec,
        env.full_done_spec,
        env.full_state_spec,
    ):
        if key in specs.keys(True, True):
            return specs[key]
    raise KeyError(f"{key!r} is in none of the env's specs")


def frame_bytes(env: EnvBase, keys: Sequence[NestedKey]) -> int:
    """Bytes of one frame in a replay storage holding the entries ``keys`` of ``env``.

    Each entry takes the size of its spec without the env's batch dims times the
    size of its dtype; an entry under ``"next"`` has the spec of the same key at
    ``s``. The buffer's index entry (``int64``) is counted too.

    Args:
        env (EnvBase): the env whose transitions are stored (its specs).
        keys (sequence of NestedKey): the stored entries, e.g.
            :meth:`~torchrl_safe_marl.algorithms.Algorithm.replay_keys`.

    Raises:
        KeyError: for a key that no spec of ``env`` describes.

    Examples:
        >>> from torchrl_safe_marl.envs import ParticleEnv
        >>> env = ParticleEnv("navigation", n_agents=3, num_envs=4)
        >>> observation = env.observation_spec["agents", "observation"].shape[-1]
        >>> frame_bytes(env, [("agents", "observation"), ("next", "agents", "observation")]) == (
        ...     2 * 3 * observation * 4 + 8
        ... )
        True
    """
    batch_dims = len(env.batch_size)
    total = torch.empty((), dtype=INDEX_DTYPE).element_size()
    for key in keys:
        spec = _leaf_spec(env, key)
        numel = math.prod(spec.shape[batch_dims:])
        total += numel * torch.empty((), dtype=spec.dtype).element_size()
    return total


def available_memory(device: torch.device | str = "cpu") -> int:
    """Bytes of memory that can still be allocated on ``device``.

    On the CPU, ``MemAvailable`` of ``/proc/meminfo`` (the free memory plus what the
    kernel can reclaim), or the free pages where there is no such file; on a CUDA
    device, its free memory (:func:`torch.cuda.mem_get_info`).
    """
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024  # the file counts kB
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def free_disk(path: str | Path) -> int:
    """Free bytes on the file system of ``path``, or of its nearest existing parent."""
    path = Path(path).absolute()
    while not path.exists():
        path = path.parent
    return shutil.disk_usage(path).free


def check_storage_size(
    size: int,
    bytes_per_frame: int,
    storage: str = "memory",
    *,
    device: torch.device | str = "cpu",
    scratch_dir: str | Path | None = None,
) -> None:
    """Raise a :class:`ConfigError` if ``size`` frames do not fit where ``storage`` keeps them.

    ``memory`` is checked against :func:`available_memory` of ``device``, ``memmap``
    against :func:`free_disk` of ``scratch_dir``; the storage may take
    :data:`USABLE_FRACTION` of either. The message names ``buffer.size``, the bytes
    it would need, the bytes per frame and the largest ``buffer.size`` that fits.

    Args:
        size (int): ``buffer.size``, in frames.
        bytes_per_frame (int): from :func:`frame_bytes`.
        storage (str): ``buffer.storage``, one of :data:`STORAGES`.

    Keyword Args:
        device (torch.device or str): where a ``memory`` storage is allocated.
        scratch_dir (str or Path, optional): where a ``memmap`` storage writes its files.

    Examples:
        >>> check_storage_size(10**12, 500)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_safe_marl.errors.ConfigError: buffer.size=1000000000000 needs 500,000.0 GB of memory...
    """
    if storage not in STORAGES:
        raise ConfigError(f"buffer.storage={storage!r} is unknown; known: {list(STORAGES)}")
    needed = size * bytes_per_frame
    if storage == "memory":
        available = available_memory(device)
        where = "of memory" if torch.device(device).type == "cpu" else f"of memory on {device}"
        has = f"the {_gb(available)} available"
        advice = "lower buffer.size or set buffer.storage=memmap (files in buffer.scratch_dir)"
    else:
        if not scratch_dir:
            raise ConfigError("buffer.storage=memmap needs a directory in buffer.scratch_dir")
        available = free_disk(scratch_dir)
        where = "of disk"
        has = f"the {_gb(available)} free in buffer.scratch_dir={scratch_dir}"
        advice = "lower buffer.size or set buffer.scratch_dir to a larger disk"
    usable = int(available * USABLE_FRACTION)
    if needed <= usable:
        return
    raise ConfigError(
        f"buffer.size={size} needs {_gb(needed)} {where} for the replay storage "
        f"({bytes_per_frame:,} bytes per stored frame), more than {USABLE_FRACTION:.0%} of "
        f"{has}; the largest buffer.size that fits is {usable // bytes_per_frame}: {advice}"
    )


def _storage_name(storage: LazyTensorStorage) -> str:
    """``buffer.storage`` of a storage built by :func:`build_storage`."""
    return "memmap" if isinstance(storage, LazyMemmapStorage) else "memory"


@contextmanager
def reporting_failed_allocation(
    storage: LazyTensorStorage, frames: TensorDictBase
) -> Iterator[None]:
    """Turn a failed allocation of ``storage``, at its first write of ``frames``, into a
    :class:`ConfigError`.

    TorchRL allocates a lazy storage at its first write (a buffer's ``extend``, or a
    storage's ``set``). A ``RuntimeError``, ``MemoryError`` or ``OSError`` raised in
    the block while ``storage`` is still not :attr:`initialized` becomes one line
    naming ``buffer.size``, ``buffer.storage`` and the bytes it would take (those of a
    frame of ``frames``); once the storage is allocated, errors pass as they are.

    Args:
        storage (LazyTensorStorage): from :func:`build_storage`.
        frames (TensorDictBase): what the block writes, one frame or a batch of them.

    Examples:
        >>> from tensordict import TensorDict
        >>> storage = build_storage(1000, "memory")
        >>> frames = TensorDict({"x": torch.zeros(4, 5)}, batch_size=[4])
        >>> with reporting_failed_allocation(storage, frames):  # doctest: +ELLIPSIS
        ...     raise MemoryError()
        Traceback (most recent call last):
        ...
        torchrl_safe_marl.errors.ConfigError: buffer.size=1000: allocating the replay storage ...
    """
    try:
        yield
    except (RuntimeError, MemoryError, OSError) as error:
        if storage.initialized:  # allocated: the error is not the allocation's
            raise
        name = _storage_name(storage)
        bytes_per_frame = frames.bytes() // max(frames.numel(), 1)
        reason = " ".join(str(error).split()) or type(error).__name__
        raise ConfigError(
            f"buffer.size={storage.max_size}: allocating the replay storage "
            f"(buffer.storage={name}, "
            f"{_gb(storage.max_size * bytes_per_frame)} at {bytes_per_frame:,} bytes "
            f"per stored frame) failed: {reason[:300]}; lower buffer.size"
            + (" or set buffer.storage=memmap" if name == "memory" else "")
        ) from error


def build_storage(
    size: int,
    storage: str = "memory",
    *,
    device: torch.device | str = "cpu",
    scratch_dir: str | Path | None = None,
    bytes_per_frame: int | None = None,
) -> LazyTensorStorage:
    """The replay storage of ``buffer.storage``, checked against the room it would take.

    Args:
        size (int): ``buffer.size``, in frames.
        storage (str): ``buffer.storage``: ``"memory"`` or ``"memmap"``.

    Keyword Args:
        device (torch.device or str): where a ``memory`` storage is allocated.
        scratch_dir (str or Path, optional): the directory of a ``memmap`` storage's
            files (``buffer.scratch_dir``); it must not exist yet or be empty, since
            it is removed with the storage.
        bytes_per_frame (int, optional): from :func:`frame_bytes`; when given,
            :func:`check_storage_size` runs first.

    Raises:
        ConfigError: for an unknown ``storage``, a ``memmap`` storage without an
            empty ``scratch_dir``, or a ``size`` that does not fit.

    Examples:
        >>> storage = build_storage(1000, "memory", bytes_per_frame=500)
        >>> type(storage).__name__, storage.max_size
        ('LazyTensorStorage', 1000)
    """
    if storage not in STORAGES:
        raise ConfigError(f"buffer.storage={storage!r} is unknown; known: {list(STORAGES)}")
    if storage == "memmap":
        if not scratch_dir:
            raise ConfigError("buffer.storage=memmap needs a directory in buffer.scratch_dir")
        scratch_dir = Path(scratch_dir)
        if scratch_dir.exists() and (not scratch_dir.is_dir() or any(scratch_dir.iterdir())):
            raise ConfigError(
                f"buffer.scratch_dir={scratch_dir} must be a new or empty directory: the "
                "replay storage's files are removed with it at the end of the run"
            )
    if bytes_per_frame is not None:
        check_storage_size(size, bytes_per_frame, storage, device=device, scratch_dir=scratch_dir)
    if storage == "memory":
        return LazyTensorStorage(size, device=device)
    # its files in scratch_dir are removed with the storage
    return LazyMemmapStorage(size, scratch_dir=scratch_dir, auto_cleanup=True)
