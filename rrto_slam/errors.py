"""Exceptions that the command line turns into one-line messages (see ``rrto_slam.cli``)."""


class RrtoError(Exception):
    """Base class of every error rrto-slam reports to its user without a traceback."""

    exit_code = 1


class InputError(RrtoError, ValueError):
    """The input (a path, a file's contents, a command-line value) cannot be used; the message names it."""

    exit_code = 2


class DiskFullError(RrtoError):
    """No space left where a file was being written; the message names the file system and the file."""

    def __init__(self, path, detail: str = ""):
        from pathlib import Path

        self.path = Path(path)
        more = f" ({detail})" if detail else ""
        super().__init__(f"no space left on {_mount_point(self.path)} while writing {self.path}{more}")


def _mount_point(path) -> str:
    p = path.resolve().parent
    while not p.is_mount() and p != p.parent:
        p = p.parent
    return str(p)
