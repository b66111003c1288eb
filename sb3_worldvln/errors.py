"""The exception for a bad value the user gave on the command line."""

from __future__ import annotations


class UsageError(ValueError):
    """A value the user gave is not valid; the message names it and what is valid, in one line.

    ``sb3_worldvln.cli.main`` prints it as ``sb3-worldvln COMMAND: error: MESSAGE`` and exits with code 2,
    as argparse does for a malformed option. Only this type is caught there: any other exception is a bug
    and keeps its traceback. A ValueError, so Python callers that catch ValueError still do.
    """
