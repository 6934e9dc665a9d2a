"""A training run's curves figure (losses and accuracies per epoch) as PNG bytes: here, or in worker processes.

``sv.runs`` logs it as each run's curves.png. Drawing holds the GIL (threads would not overlap it), so
``curves_pngs`` hands a group's figures to a process pool when it is given one: on the GPU path a group of 32
runs otherwise ends one run after another, the figure being the largest part of each (reports/performance.md).
Importing this module costs matplotlib only (what a pool's workers import).
"""

from __future__ import annotations

import functools
import io
import threading
from collections.abc import Callable, Sequence

from matplotlib.figure import Figure

CURVES_DPI = 80


def curves_png(epochs: list[int], curves: dict[str, list[float]]) -> bytes:
    """``curves_figure`` as PNG bytes (Agg, ``CURVES_DPI``)."""
    buf = io.BytesIO()
    curves_figure(epochs, curves).savefig(buf, dpi=CURVES_DPI, format="png")
    return buf.getvalue()


def curves_pngs(items: Sequence[tuple[list[int], dict[str, list[float]]]], pool=None) -> list[Callable[[], bytes]]:
    """One callable per (epochs, curves) that returns its PNG: drawn in ``pool`` (a ``concurrent.futures``
    process pool) from now on when there is a pool and more than one figure, else here when called. A pool that
    fails (a lost worker, shut down) costs nothing but the time: that figure is then drawn here."""
    if pool is None or len(items) < 2:
        return [functools.partial(curves_png, e, c) for e, c in items]
    out = []
    for epochs, curves in items:
        try:
            fut = pool.submit(curves_png, epochs, curves)
        except Exception:  # noqa: BLE001 - a closed or broken pool: draw here
            fut = None
        out.append(functools.partial(_drawn, fut, epochs, curves))
    return out


def _drawn(fut, epochs, curves) -> bytes:
    if fut is not None:
        try:
            return fut.result()
        except Exception:  # noqa: BLE001 - the worker's failure; drawing here raises a real error again
            pass
    return curves_png(epochs, curves)


def curves_figure(epochs: list[int], curves: dict[str, list[float]]) -> Figure:
    """Losses (log scale) left, accuracies right: this thread's figure, redrawn (valid until its next call here).

    Made with the Agg canvas, no pyplot state. One figure per thread, its lines and legends replaced for each run:
    building a figure's axes, ticks and text anew cost about as much as drawing it, and the figure was three
    quarters of a finished run's logging (reports/performance.md, 2026-12-22)."""
    canvas = getattr(_CANVAS, "value", None)
    if canvas is None:
        canvas = _CANVAS.value = _CurvesCanvas()
    return canvas.draw(epochs, curves)


class _CurvesCanvas:
    def __init__(self):
        self.fig = Figure(figsize=(10, 4))  # fixed margins: constrained layout triples the time per run
        self.ax_loss, self.ax_acc = self.fig.subplots(1, 2)
        self.ax_loss.set(xlabel="epoch", ylabel="MSE (litres$^2$)", yscale="log", title="loss")
        self.ax_acc.set(xlabel="epoch", ylabel="accuracy (%)", title="eval accuracy")
        self.fig.subplots_adjust(left=0.07, right=0.98, bottom=0.13, top=0.91, wspace=0.22)

    def draw(self, epochs: list[int], curves: dict[str, list[float]]) -> Figure:
        axes = (self.ax_loss, self.ax_acc)
        for ax in axes:  # the last run's lines and legend out, the colour cycle back to its start
            for line in list(ax.lines):
                line.remove()
            if ax.get_legend() is not None:
                ax.get_legend().remove()
            ax.set_prop_cycle(None)
        for key, values in curves.items():
            if "loss" in key:
                self.ax_loss.plot(epochs, values, label=key)
            elif key.startswith("eval_acc_"):
                self.ax_acc.plot(epochs, values, label=key)
        for ax in axes:
            ax.relim()  # limits from this run's lines alone
            ax.autoscale_view()
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize="small")
        return self.fig


_CANVAS = threading.local()  # Figures are not thread-safe: the batched executor's groups log from threads
