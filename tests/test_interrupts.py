"""StopRequest: the first SIGINT/SIGTERM becomes a flag, the second interrupts; it leaves alone
a process that chose its own handlers (a study's executor worker) and threads other than main."""

from __future__ import annotations

import signal
import threading

import pytest

from fusiondrive.interrupts import StopRequest


@pytest.mark.parametrize("first", [signal.SIGINT, signal.SIGTERM])
def test_the_first_signal_is_a_request_and_the_second_interrupts(first):
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    if before[signal.SIGINT] is not signal.default_int_handler:
        pytest.skip("this test process does not have Python's own Ctrl-C handler")
    with StopRequest() as stop:
        assert stop.requested is None
        signal.raise_signal(first)
        assert stop.requested == first.name  # still running: the loop decides when to stop
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGTERM)
    assert {sig: signal.getsignal(sig) for sig in before} == before


def test_a_process_that_ignores_ctrl_c_keeps_its_handlers():
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # as an executor worker does
    try:
        term = signal.getsignal(signal.SIGTERM)
        with StopRequest() as stop:
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            assert signal.getsignal(signal.SIGTERM) is term
        assert stop.requested is None
    finally:
        signal.signal(signal.SIGINT, previous)


def test_outside_the_main_thread_it_installs_nothing():
    seen = []

    def enter() -> None:
        with StopRequest() as stop:
            seen.append(signal.getsignal(signal.SIGTERM))
        seen.append(stop.requested)

    term = signal.getsignal(signal.SIGTERM)
    thread = threading.Thread(target=enter)
    thread.start()
    thread.join()
    assert seen == [term, None]
