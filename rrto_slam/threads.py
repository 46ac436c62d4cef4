"""The second thread of ``overlap_stages``: where a stage that reads nothing the main thread writes runs beside it."""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor


class SecondThread:
    """``SecondThread(enabled)``: :meth:`run` a call on one worker thread (started on first use), or, disabled,
    here and now. What runs there reads only what the caller's thread leaves alone until it asks for the result,
    and the kernels are deterministic, so the results do not depend on which thread runs what, or when."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self._pool: ThreadPoolExecutor | None = None

    def executor(self) -> ThreadPoolExecutor | None:
        """The worker (one thread, started on first use); None when disabled."""
        if not self.enabled:
            return None
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rrto-beside")
        return self._pool

    def run(self, fn, *args) -> Future:
        """``fn(*args)`` on the worker, else at once; ``.result()`` either way."""
        pool = self.executor()
        if pool is None:
            done = Future()
            done.set_result(fn(*args))
            return done
        return pool.submit(fn, *args)
