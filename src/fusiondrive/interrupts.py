"""Stopping a long loop at a clean point on Ctrl-C or SIGTERM (the training loop uses it).

A KeyboardInterrupt raised in the middle of an update leaves the weights and optimizer state
half-changed, so nothing can be saved from there. ``StopRequest`` turns the first SIGINT or
SIGTERM into a flag the loop reads between two steps: it finishes the step, saves, and stops.
A second signal interrupts at once, for a loop that does not come back to the flag.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType
from typing import Any


class StopRequest:
    """While entered, ``requested`` becomes the name of the first SIGINT/SIGTERM received.

    Installed only in the main thread and only over Python's own Ctrl-C handler: a process that
    set its own (a study's executor worker ignores SIGINT and is stopped by its parent) keeps
    its handlers, and there the signals act as they did before.
    """

    def __init__(self) -> None:
        self.requested: str | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> StopRequest:
        in_main = threading.current_thread() is threading.main_thread()
        if in_main and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.requested is not None:
            raise KeyboardInterrupt
        self.requested = signal.Signals(signum).name

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


def ignore_sigint(worker_id: int = 0) -> None:
    """``worker_init_fn`` of a DataLoader: its workers leave Ctrl-C to the training process,
    which stops at a clean step and shuts them down (they share the terminal's process group)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
