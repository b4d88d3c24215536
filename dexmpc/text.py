"""Text helpers shared by the command line, the runners and the search."""

from __future__ import annotations


def one_line(text: object, limit: int | None = None) -> str:
    """`text` as one line (every run of whitespace, newlines included, one space); with `limit`,
    at most that many characters, ending in "..." when cut."""
    out = " ".join(str(text).split())
    if limit is not None and len(out) > limit:
        out = out[: max(limit - 3, 0)] + "..."
    return out
