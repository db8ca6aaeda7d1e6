"""User-facing errors.

Everything a user can cause (a bad flag, an unknown name, a corrupted checkpoint) derives from
``ClbenchError`` so the CLI can print it as one line and exit 2, while programming errors
still raise with a traceback.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class ClbenchError(Exception):
    """An error the user caused and can fix; printed as one line by the CLI."""


class MissingExtraError(ClbenchError):
    """An optional dependency (a pip extra) is needed but not installed."""

    def __init__(self, extra: str, what: str) -> None:
        super().__init__(f"{what} needs the optional extra: pip install 'clbench[{extra}]'")
        self.extra = extra


def did_you_mean(name: str, choices: Iterable[str]) -> str:
    """A ' (did you mean X?)' suffix, or '' when nothing is close."""
    close = difflib.get_close_matches(name, list(choices), n=1, cutoff=0.5)
    return f" (did you mean {close[0]!r}?)" if close else ""
