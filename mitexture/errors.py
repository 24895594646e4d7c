"""The one exception type that the CLI turns into a one-line message and a non-zero exit,
and the one formatter that turns any exception into such a line."""

from __future__ import annotations


class MitextureError(Exception):
    """A problem with the user's input or environment, explained in one line."""


def one_line(exc: BaseException, limit: int = 240) -> str:
    """The first non-empty line of ``exc``'s message, prefixed with its type unless it is a
    :class:`MitextureError` (whose message is written for the user as it is). Library errors
    span many lines; a log, a record or a terminal wants one."""
    text = ""
    for line in str(exc).splitlines():
        line = line.strip()
        if line:
            text = line if len(line) <= limit else line[: limit - 3] + "..."
            break
    if isinstance(exc, MitextureError):
        return text or "error"
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
