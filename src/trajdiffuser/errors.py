"""Errors a user can cause. The CLI prints them as one line and exits with code 2."""

from __future__ import annotations

from typing import Any

EXCERPT_CHARS = 60  # how much of a bad value a message may echo


def excerpt(value: Any, limit: int = EXCERPT_CHARS) -> str:
    """repr(value), cut to `limit` characters: a message names a bad value, it never echoes a
    50 MB one. Large containers are not even rendered whole."""
    if isinstance(value, (list, tuple, dict, set)) and len(value) > limit:
        kind = type(value).__name__
        return f"<{kind} of {len(value)} items>"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class UserError(ValueError):
    """Bad input from a user: a file, a field, an argument. Never a bug in the library."""


class ProblemError(UserError):
    """A problem field is invalid; names the field, the value and what is allowed."""

    def __init__(self, field: str, value: Any, allowed: str) -> None:
        self.field, self.value, self.allowed = field, value, allowed
        shown = "" if value is None else f" = {excerpt(value)}"
        super().__init__(f"problem field '{field}'{shown}: {allowed}")


class GuessError(UserError):
    """An initial-guess file does not fit the problem."""
