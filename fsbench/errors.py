"""Errors a user can act on: what was wrong, the valid choices, and the command that fixes it.

Every user-facing failure in fsbench raises a subclass of :class:`FsbenchError`, so the CLI can print
the message without a traceback and scripts can catch one type.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class FsbenchError(Exception):
    """Base class of every error fsbench raises on bad input or bad data."""


class UnknownNameError(FsbenchError, KeyError):
    """A name (variant, env, method, suite, ...) that is not in the catalog.

    The message lists the valid choices (or how to list them, when there are many) and the closest
    matches, in the spirit of Gymnasium's "did you mean" for unknown env ids.
    """

    def __init__(self, what: str, name: str, choices: Iterable[str], list_command: str | None = None):
        self.what = what
        self.name = name
        self.choices = sorted(set(choices))
        self.suggestions = difflib.get_close_matches(name, self.choices, n=3, cutoff=0.5)
        parts = [f"unknown {what} {name!r}."]
        if self.suggestions:
            parts.append("Did you mean " + " or ".join(repr(s) for s in self.suggestions) + "?")
        if len(self.choices) <= 12:
            parts.append("Valid choices: " + ", ".join(self.choices) + ".")
        else:
            shown = ", ".join(self.choices[:8])
            parts.append(f"{len(self.choices)} valid choices, e.g. {shown}, ...")
        if list_command:
            parts.append(f"List them with `{list_command}`.")
        super().__init__(" ".join(parts))

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0])


class DataError(FsbenchError):
    """A data file that is missing, corrupt or does not match its manifest."""

    def __init__(self, message: str, path: object = None, rebuild: str | None = None):
        self.path = path
        self.rebuild = rebuild
        text = message
        if path is not None:
            text += f" (file: {path})"
        if rebuild:
            text += f". Rebuild it with `{rebuild}`"
        super().__init__(text + ("" if text.endswith(".") else "."))
