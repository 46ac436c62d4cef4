"""Progress bars and the process's peak memory, shared by the long-running commands."""

from __future__ import annotations

import resource


class NoBar:
    """What :func:`progress_bar` gives when progress is off: the same calls, doing nothing."""

    def update(self, n):
        pass

    def set_postfix(self, **kw):
        pass

    def close(self):
        pass


def progress_bar(total: int, enabled: bool, initial: int = 0, unit: str = "frame", desc: str = "tracking"):
    """A tqdm bar whose rate (and so its ETA) is the mean over the items since the first one this process did:
    the first item of a run also compiles the kernels and builds the first models, several times a later one's
    cost, and an average (not tqdm's default moving average of the last few) steadies as the run goes on."""
    if not enabled:
        return NoBar()
    from tqdm import tqdm

    class SteadyBar(tqdm):
        def update(self, n=1):
            first = not getattr(self, "_warm", False)
            out = super().update(n)
            if first:  # the clock starts after the first item, which the rate leaves out
                self._warm = True
                self.start_t = self._time()
                self.initial = self.n
            return out

    return SteadyBar(total=total, initial=initial, unit=unit, desc=desc, dynamic_ncols=True, smoothing=0)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
