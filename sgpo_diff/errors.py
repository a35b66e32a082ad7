"""The project's error for bad input, and the one-line form of an exception inside such an error."""

from __future__ import annotations

__all__ = ["ConfigError", "one_line"]


def one_line(e: BaseException, limit: int = 300) -> str:
    """``Type: first line of the message``, at most ``limit`` characters: an exception inside a one-line error."""
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}"[:limit]


class ConfigError(ValueError):
    """A bad configuration: the message names the key and what to do."""
