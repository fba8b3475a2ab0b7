"""The figures of ``usdskin eval --plots DIR`` (matplotlib, Agg, no window).

- ``error_px.png``: the 2D error against frame number, ∞-norm (the paper's Fig. 6a) and
  RMSE (Fig. 6b), over visible vertices: the result, the compared result (e.g. a run
  without drift correction, ``--compare``) and the body-attached baseline.
- ``error_mm.png``: the 3D ∞-norm (Fig. 7 bottom) and RMSE in mm, the same curves.
- ``heatmap_mm.png``: each vertex's 3D error in mm drawn on the rest pose (Fig. 7 top and
  middle) at the Table I frames: a row for the baseline (the body), one for the result
  and one for the compared result. The rest pose is the reference skin as the first
  camera sees it (``uv_px`` of the first frame, y down like the plate); colours are
  interpolated across each triangle; each row has its own scale.

matplotlib is an optional dependency (``pip install 'usdskin[plots]'``): a plotting
library is the sound way to get axes, legends and colour bars right, and the tracker
itself never imports it.
"""

from __future__ import annotations

import logging
import os

import numpy as np

from usdskin.errors import OutputError, UsageError
from usdskin.evaluation.scoring import Evaluation, Truth, table_rows, vertex_errors_mm

_STYLE = {"result": dict(color="tab:blue", lw=1.8), "compare": dict(color="black", lw=1.4, ls="--"),
          "baseline": dict(color="tab:red", lw=1.4)}


def _figure(width: float, height: float):
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise UsageError("--plots needs matplotlib: pip install 'usdskin[plots]'") from None
    logging.getLogger("matplotlib").setLevel(logging.WARNING)  # no font-cache chatter in farm logs
    fig = Figure(figsize=(width, height), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: str) -> str:
    try:
        fig.savefig(path, metadata={"Software": None})
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc.strerror}") from None
    return path


def _curves(ax, ev: Evaluation, compare: Evaluation | None, get, base, labels: tuple[str, str]) -> None:
    x = [r.number for r in ev.rows]
    ax.plot(x, [get(r) for r in ev.rows], label=labels[0], **_STYLE["result"])
    if compare is not None:
        ax.plot([r.number for r in compare.rows], [get(r) for r in compare.rows], label=labels[1],
                **_STYLE["compare"])
    ax.plot(x, [base(r) for r in ev.rows], label="body-attached baseline", **_STYLE["baseline"])
    ax.set_xlabel("frame")
    ax.grid(alpha=0.3)
    ax.set_xlim(x[0], max(x[-1], x[0] + 1))
    ax.set_ylim(bottom=0)


def _error_figure(ev: Evaluation, compare: Evaluation | None, labels: tuple[str, str], unit: str,
                  path: str) -> str:
    fig = _figure(10.0, 3.8)
    a, b = fig.subplots(1, 2)
    if unit == "px":
        _curves(a, ev, compare, lambda r: r.px.max, lambda r: r.baseline_px.max, labels)
        _curves(b, ev, compare, lambda r: r.px.rmse, lambda r: r.baseline_px.rmse, labels)
        a.set_ylabel("2D error, ∞-norm (px)")
        b.set_ylabel("2D error, RMSE (px)")
        fig.suptitle(f"Image-space error over visible vertices ({ev.mm_per_px:.3f} mm per px)")
    else:
        _curves(a, ev, compare, lambda r: r.mm.max, lambda r: r.baseline_mm.max, labels)
        _curves(b, ev, compare, lambda r: r.mm.rmse, lambda r: r.baseline_mm.rmse, labels)
        a.set_ylabel("3D error, ∞-norm (mm)")
        b.set_ylabel("3D error, RMSE (mm)")
        fig.suptitle("3D reconstruction error over visible vertices")
    b.legend(loc="upper left", fontsize=8)
    return _save(fig, path)


def _heatmap(ev: Evaluation, truth: Truth, compare: Evaluation | None, labels: tuple[str, str],
             path: str) -> str:
    from matplotlib.tri import Triangulation

    picked = table_rows(ev.rows)
    numbers = [r.number for r in picked]
    rest = truth.uv[0]
    tri = Triangulation(rest[:, 0], rest[:, 1], ev.triangles)
    rows = [("body-attached baseline", [truth.body_attached[n - 1] for n in numbers],
             list(range(len(numbers))))]
    pos = {k + 1: j for j, k in enumerate(ev.indices)}
    rows.append((labels[0], [ev.points[pos[n]] for n in numbers], None))
    if compare is not None:
        cpos = {k + 1: j for j, k in enumerate(compare.indices)}
        have = [n for n in numbers if n in cpos]
        rows.append((labels[1], [compare.points[cpos[n]] for n in have], [numbers.index(n) for n in have]))
    span = np.ptp(rest, axis=0)
    aspect = float(np.clip(span[1] / max(span[0], 1e-9), 0.2, 3.0))
    fig = _figure(3.4 * len(numbers) + 1.4, (3.4 * aspect + 0.7) * len(rows) + 0.5)
    axes = np.atleast_2d(fig.subplots(len(rows), len(numbers), squeeze=False))
    for i, (name, pts, cols) in enumerate(rows):
        cols = list(range(len(numbers))) if cols is None else cols
        errs = [vertex_errors_mm(truth, p[None], [numbers[c] - 1])[0] for p, c in zip(pts, cols, strict=True)]
        vmax = max(float(np.percentile(np.concatenate(errs), 99.5)), 1e-6) if errs else 1.0
        mappable = None
        for j in range(len(numbers)):
            ax = axes[i, j]
            ax.set_aspect("equal")
            ax.invert_yaxis()
            ax.set_xticks([])
            ax.set_yticks([])
            if j not in cols:
                ax.set_axis_off()
                continue
            e = errs[cols.index(j)]
            mappable = ax.tripcolor(tri, e, shading="gouraud", cmap="inferno", vmin=0.0, vmax=vmax)
            if i == 0:
                ax.set_title(f"frame {numbers[j]}")
            if j == 0:
                ax.set_ylabel(name, fontsize=9)
        if mappable is not None:
            fig.colorbar(mappable, ax=list(axes[i]), label="3D error (mm)", shrink=0.9)
    fig.suptitle("Per-vertex 3D error on the rest pose (first camera's view)")
    return _save(fig, path)


def write_plots(ev: Evaluation, truth: Truth, out_dir: str, compare: Evaluation | None = None,
                labels: tuple[str, str] | None = None) -> list[str]:
    """Write the three figures into ``out_dir`` (created); returns their paths.

    ``labels`` name the result and the compared result in legends (default: their file names).
    """
    if labels is None:
        labels = (f"tracked ({os.path.basename(ev.result)})",
                  f"compared ({os.path.basename(compare.result)})" if compare else "")
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create {out_dir}: {exc.strerror}") from None
    return [
        _error_figure(ev, compare, labels, "px", os.path.join(out_dir, "error_px.png")),
        _error_figure(ev, compare, labels, "mm", os.path.join(out_dir, "error_mm.png")),
        _heatmap(ev, truth, compare, labels, os.path.join(out_dir, "heatmap_mm.png")),
    ]
