"""The selection step between the grid's two stages (paper Sec. V-B -> V-C), written once.

Stage-1 runs (read back from the tracking store) -> Table II -> the selected triplets ->
the stage-2 tasks. ``run`` uses it to start stage 2, ``tasks`` to list it and ``report``
to report it, so all three always agree on what stage 2 is.
"""

from __future__ import annotations

from collections.abc import Sequence

import pandas as pd

from .session import GridSession
from .tables import compute_table2, select_triplets
from .tasks import Task

INPUT_KINDS = ("baseline", "transfer")  # the stage-1 runs Table II is computed from


def inputs(stage1: Sequence[Task]) -> list[Task]:
    """The stage-1 tasks whose runs the selection reads."""
    return [t for t in stage1 if t.kind in INPUT_KINDS]


def select(raw1: pd.DataFrame, spec: dict) -> dict[int, tuple[int, int]]:
    """{number of source robots: (SL, HL)} from the raw frame of the stage-1 runs (``collect.collect_runs``)."""
    return select_triplets(compute_table2(raw1, spec))


def stage2(session: GridSession, raw1: pd.DataFrame) -> tuple[dict[int, tuple[int, int]], list[Task]]:
    """The selection and the stage-2 tasks it gives."""
    selection = select(raw1, session.spec())
    return selection, session.stage2(selection)


def tag(selection: dict[int, tuple[int, int]]) -> str:
    """The selection as the invocation run's ``sv_selection`` tag."""
    return ";".join(f"{n}src:sl{sl}:hl{hl}" for n, (sl, hl) in sorted(selection.items())) or "none"
