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


def progress_bar(total: int, enabled: bool, initial: int = 0, unit: str = "frame", desc: str = "tracking",
                 after=None):
    """A tqdm bar whose rate (and so its ETA) is the mean over the items since the first one this process did:
    the first item of a run also compiles the kernels and builds the first models, several times a later one's
    cost, and an average (not tqdm's default moving average of the last few) steadies as the run goes on.

    ``after``: a function giving the estimated seconds of the work that follows the items (the bundle adjustment),
    which the ETA adds to the items' own remaining time."""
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

        @property
        def format_dict(self):
            d = super().format_dict
            done = d["n"] - d["initial"]
            known = done > 0 and d["elapsed"] > 0 and d["total"]
            left = (d["total"] - d["n"]) * d["elapsed"] / done + (after() if after else 0.0) if known else None
            d["eta"] = tqdm.format_interval(left) if left is not None else "?"
            return d

    return SteadyBar(total=total, initial=initial, unit=unit, desc=desc, dynamic_ncols=True, smoothing=0,
                     bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{eta}, {rate_fmt}{postfix}]")


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
