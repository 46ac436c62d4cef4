"""Ctrl-C and SIGTERM inside a run are raised at the next stop point, never inside a kernel call."""
import signal
import threading

import pytest

from rrto_slam.stopping import Terminated, deferred_stops, stop_point


@pytest.fixture(autouse=True)
def ctrl_c_handled():
    """Ctrl-C raising as in a shell's foreground process (a pytest-xdist worker starts with it ignored)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_a_signal_waits_for_the_next_stop_point():
    steps = []
    with pytest.raises(Terminated):
        with deferred_stops():
            signal.raise_signal(signal.SIGTERM)
            steps.append("the step the signal landed in goes on")
            stop_point()
            steps.append("never")
    assert steps == ["the step the signal landed in goes on"]
    stop_point()  # nothing left pending


def test_ctrl_c_is_a_keyboard_interrupt_and_a_second_signal_raises_at_once():
    with pytest.raises(KeyboardInterrupt) as first:
        with deferred_stops():
            signal.raise_signal(signal.SIGINT)
            stop_point()
    assert type(first.value) is KeyboardInterrupt
    with pytest.raises(Terminated):
        with deferred_stops():
            signal.raise_signal(signal.SIGINT)
            signal.raise_signal(signal.SIGTERM)  # the user insists
            pytest.fail("the second signal did not raise")


def test_a_request_after_the_last_stop_point_is_raised_as_the_block_ends():
    with pytest.raises(KeyboardInterrupt):
        with deferred_stops():
            signal.raise_signal(signal.SIGINT)
    stop_point()


def test_only_the_main_thread_stops_and_the_handlers_come_back():
    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    raised_beside = []

    def beside():
        try:
            stop_point()
        except KeyboardInterrupt:
            raised_beside.append(True)

    with pytest.raises(Terminated):
        with deferred_stops():
            signal.raise_signal(signal.SIGTERM)
            t = threading.Thread(target=beside)
            t.start()
            t.join()
            stop_point()
    assert raised_beside == []
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before


def test_an_ignored_ctrl_c_stays_ignored():
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with deferred_stops():
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            signal.raise_signal(signal.SIGINT)
            stop_point()
    finally:
        signal.signal(signal.SIGINT, previous)
