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
    if not enabled:
        return NoBar()
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit=unit, desc=desc, dynamic_ncols=True)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
