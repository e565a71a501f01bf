"""Interrupting a run: SIGINT and SIGTERM (and submitit's preemption signal) ask it to
stop after its round, so that it can write a checkpoint first (:class:`StopSignals`);
the run then raises :class:`Interrupted`.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

# the signal submitit has SLURM send before a time limit (its handler then requeues the job)
SUBMITIT_SIGNAL = "SIG" + os.environ.get("SUBMITIT_PREEMPT_SIGNAL", "USR2")


class Interrupted(Exception):
    """A run stopped by a signal after finishing its round and writing a checkpoint.

    Attributes:
        signal_name (str): ``SIGINT``, ``SIGTERM``, ...
        frames (int): the frames done.
        checkpoint (Path): the checkpoint written, to resume from.
    """

    def __init__(self, signal_name: str, frames: int, checkpoint: Path) -> None:
        self.signal_name, self.frames, self.checkpoint = signal_name, frames, checkpoint
        super().__init__(
            f"interrupted by {signal_name} after {frames:,} frames; checkpoint: {checkpoint}"
        )


class StopSignals:
    """SIGINT and SIGTERM (and submitit's preemption signal, where submitit handles it)
    ask a run to stop once its round is done; a second one, sent at least
    :data:`REPEAT_AFTER_S` later, stops it at once. A copy of the first that arrives
    sooner (a wrapper such as ``timeout`` forwarding the scheduler's signal to a job
    step that got it too) is not a second request.

    Installed only in the main thread (the only one that can set handlers).
    """

    REPEAT_AFTER_S = 1.0

    def __init__(self) -> None:
        self.received: int | None = None
        self._received_at = 0.0
        self._previous: dict[int, Any] = {}

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for name in ("SIGINT", "SIGTERM", SUBMITIT_SIGNAL):
            signum = getattr(signal, name, None)
            if signum is None or signum in self._previous:
                continue
            previous = signal.getsignal(signum)
            if name == SUBMITIT_SIGNAL and not callable(previous):
                continue  # not run by submitit: nothing to chain to
            self._previous[signum] = previous
            signal.signal(signum, self._note)

    def _note(self, signum: int, frame: Any) -> None:
        name = signal.Signals(signum).name
        if self.received is not None:
            if time.monotonic() - self._received_at < self.REPEAT_AFTER_S:
                return  # the same request, delivered twice
            self.restore()
            raise KeyboardInterrupt(f"a second {name}: stopped without finishing the round")
        self.received, self._received_at = signum, time.monotonic()
        print(
            f"\n{name}: finishing the round, then writing a checkpoint "
            "(send it again to stop at once)",
            file=sys.stderr,
            flush=True,
        )

    @property
    def name(self) -> str:
        return signal.Signals(self.received).name if self.received is not None else ""

    def chain(self) -> None:
        """For submitit's signal, call submitit's handler (it requeues the job and exits).

        The handlers SIGINT and SIGTERM had before are not called: Python's raises
        ``KeyboardInterrupt``, submitit's only logs, and TorchRL's (a memmap storage's)
        removes the storage's files and kills the process, which the files' ``atexit``
        cleanup does too once the run has exited in its own way.
        """
        previous = self._previous.get(self.received)
        if self.name == SUBMITIT_SIGNAL and callable(previous):
            self.restore()
            previous(self.received, None)

    def restore(self) -> None:
        for signum, previous in self._previous.items():
            signal.signal(signum, previous)
        self._previous.clear()


@contextmanager
def signals_ignored(ignore: bool) -> Iterator[None]:
    """SIGINT and SIGTERM ignored meanwhile: worker processes started then inherit it, and
    leave the main process to finish the round and shut them down."""
    if not ignore or threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
