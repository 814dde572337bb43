"""Errors a user can cause. The CLI prints them as one line and exits with code 2."""

from __future__ import annotations

from typing import Any


class UserError(ValueError):
    """Bad input from a user: a file, a field, an argument. Never a bug in the library."""


class ProblemError(UserError):
    """A problem field is invalid; names the field, the value and what is allowed."""

    def __init__(self, field: str, value: Any, allowed: str) -> None:
        self.field, self.value, self.allowed = field, value, allowed
        shown = "" if value is None else f" = {value!r}"
        super().__init__(f"problem field '{field}'{shown}: {allowed}")


class GuessError(UserError):
    """An initial-guess file does not fit the problem."""
