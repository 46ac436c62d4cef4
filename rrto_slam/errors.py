"""Exceptions that the command line turns into one-line messages (see ``rrto_slam.cli``)."""


class RrtoError(Exception):
    """Base class of every error rrto-slam reports to its user without a traceback."""

    exit_code = 1


class InputError(RrtoError, ValueError):
    """The input (a path, a file's contents, a command-line value) cannot be used; the message names it."""

    exit_code = 2
