"""Markdown helpers every report writer shares (one copy of the table layout and number formats)."""

from __future__ import annotations

import math
from collections.abc import Sequence


def table(header: Sequence[str], rows: Sequence[Sequence[object]], compact: bool = False) -> str:
    """A GitHub table; ``compact`` rules the header with ``|---|`` (the tuned-comparison READMEs' style)."""
    rule = "|" + "---|" * len(header) if compact else "| " + " | ".join("---" for _ in header) + " |"
    lines = ["| " + " | ".join(header) + " |", rule]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows])


def frame_table(df) -> str:
    """A DataFrame as a compact table, floats to 4 significant digits."""
    rows = [[f"{v:.4g}" if isinstance(v, float) else str(v) for v in r.values] for _, r in df.iterrows()]
    return table([str(c) for c in df.columns], rows, compact=True)


def number(v, nd: int = 0) -> str:
    """A float to ``nd`` decimals; "–" for a missing or non-finite value."""
    try:
        v = float(v)
    except (TypeError, ValueError):
        return "–"
    return "–" if not math.isfinite(v) else f"{v:.{nd}f}"
