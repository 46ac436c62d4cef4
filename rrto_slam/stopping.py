"""Stopping a long run between two steps, not inside one.

Python runs a signal's handler in the main thread between any two bytecodes, so a KeyboardInterrupt raised there
can land while a Numba dispatcher is converting its arguments (it then surfaces as ``SystemError: ... returned a
result with an exception set``, a traceback instead of ``interrupted``), halfway through an import, or between
two writes of one state update. Inside :func:`deferred_stops` (the frame loop of ``track``, the iterations of
``refine``), the first Ctrl-C or SIGTERM only records the request; the work raises it at its next
:func:`stop_point`: each Levenberg-Marquardt iteration, Adam step and map step, and each frame. So a run stops
within one step (tens of milliseconds at 160x120), with its checkpoint and ``interrupted``, as before. A second
signal raises at once, wherever the work is.

Only the main thread raises: a stage running on the second thread (``overlap_stages``) finishes its job, and the
main thread stops at its own next stop point.
"""
from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

__all__ = ["Terminated", "deferred_stops", "stop_point"]


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled as Ctrl-C is: the run stops, keeps its checkpoint and says ``interrupted``."""


_requested: KeyboardInterrupt | None = None  # the stop a signal asked for, not yet raised


def _stop_for(signum: int) -> KeyboardInterrupt:
    return Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


def stop_point() -> None:
    """Raise the stop a signal asked for inside :func:`deferred_stops`, if there is one (main thread only)."""
    global _requested
    if _requested is not None and threading.current_thread() is threading.main_thread():
        stop, _requested = _requested, None
        raise stop


@contextlib.contextmanager
def deferred_stops() -> Iterator[None]:
    """Within the block, SIGINT and SIGTERM are raised at the next :func:`stop_point` (a second one at once);
    a request still pending when the block ends is raised as it ends. Outside the main thread (where Python
    delivers no signal) the block runs as it is. SIGINT stays ignored where the process ignores it."""
    global _requested
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    signums = [s for s in (signal.SIGINT, signal.SIGTERM) if signal.getsignal(s) is not signal.SIG_IGN]

    def request(signum, frame):
        global _requested
        if _requested is not None:  # the second signal: at once
            _requested = None
            raise _stop_for(signum)
        _requested = _stop_for(signum)

    previous = {s: signal.signal(s, request) for s in signums}
    _requested = None
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        pending, _requested = _requested, None
    if pending is not None:  # asked for after the block's last stop point
        raise pending
