"""The text and JSON reports of ``usdskin eval``: the paper's Table I form and a summary.

Table I (Neog et al.) gives, at frames 5, 15 and 25, the 3D ∞-norm and RMSE (mean ± std)
of the reconstructed skin in mm. Here each row also has the 2D RMSE in px and the same
figures for the body-attached baseline, over the vertices the truth marks visible; a
second block gives them over all vertices; the last frame is always added.
"""

from __future__ import annotations

import math

from usdskin.evaluation.scoring import Evaluation, FrameError, Stats, summary, table_rows


def _f(x: float | None, width: int = 7, digits: int = 3) -> str:
    if x is None or not math.isfinite(x):
        return " " * (width - 1) + "-"
    return f"{x:{width}.{digits}f}"


def _visible_cells(mm: Stats, px: Stats) -> str:
    spread = f"({_f(mm.mean, 5, 2).strip()}±{_f(mm.std, 4, 2).strip()})"
    return f"{_f(mm.max)} {_f(mm.rmse)} {spread:>13s} {_f(px.rmse, 8, 3)}"


def _label(r: FrameError, last: int) -> str:
    return f"{r.number} (last)" if r.number == last else str(r.number)


def last_frame_reduction(ev: Evaluation, other: Evaluation) -> float | None:
    """``1 - e / e_other`` of the last common frame's 2D RMSE (the drift-correction figure)."""
    mine = {r.number: r for r in ev.rows}
    common = [r for r in other.rows if r.number in mine]
    if not common or not common[-1].px.rmse > 0:
        return None
    return 1.0 - mine[common[-1].number].px.rmse / common[-1].px.rmse


def format_report(ev: Evaluation, compare: Evaluation | None = None, per_frame: bool = False) -> str:
    """The report ``usdskin eval`` prints (plain text, one table per block)."""
    rows = ev.rows if per_frame else table_rows(ev.rows)
    last = ev.rows[-1].number
    n_all = ev.points.shape[1]
    out = [
        f"{ev.result} against {ev.truth_dir}",
        f"prim {ev.prim}: {len(ev.rows)} frames scored, {n_all} vertices, "
        f"{_f(ev.mm_per_px, 5, 3).strip()} mm per px on the skin (median over visible edges)",
        "",
        "Table I form, visible vertices  |  tracked result                         |  body-attached baseline",
        "  frame     n_vis |  inf mm rmse mm (mean±std mm)  px rmse |  inf mm rmse mm (mean±std mm)  px rmse",
    ]
    for r in rows:
        out.append(f"  {_label(r, last):>9s} {r.mm.n:5d} | {_visible_cells(r.mm, r.px)} | "
                   f"{_visible_cells(r.baseline_mm, r.baseline_px)}")
    out += ["", f"all {n_all} vertices   | result: inf mm  rmse mm  px rmse "
                "| baseline: inf mm  rmse mm  px rmse"]
    for r in rows:
        out.append(f"  {_label(r, last):>9s}       |     {_f(r.all_mm.max)} {_f(r.all_mm.rmse, 8)} "
                   f"{_f(r.all_px.rmse, 8)} |       {_f(r.baseline_all_mm.max)} "
                   f"{_f(r.baseline_all_mm.rmse, 8)} {_f(r.baseline_all_px.rmse, 8)}")
    s = summary(ev.rows)
    out += ["", (f"summary, mean over {s['frames']} frames (visible): 2D RMSE {_f(s['px_rmse_mean'], 0)} px "
                 f"(worst {_f(s['px_rmse_max'], 0)}), 3D RMSE {_f(s['mm_rmse_mean'], 0)} mm, worst inf-norm "
                 f"{_f(s['mm_max'], 0)} mm | baseline {_f(s['baseline_px_rmse_mean'], 0)} px, "
                 f"{_f(s['baseline_mm_rmse_mean'], 0)} mm | 3D ratio to baseline "
                 f"{_f(s['mm_over_baseline'], 0)}")]
    if s["last_over_frame25_px"] is not None:
        out.append(f"drift: 2D RMSE at the last frame / at frame 25 = {s['last_over_frame25_px']:.3f}")
    if compare is not None:
        out += ["", f"compared with {compare.result} ({compare.prim})",
                "  frame     n_vis |  inf mm rmse mm (mean±std mm)  px rmse"]
        for r in compare.rows if per_frame else table_rows(compare.rows):
            out.append(f"  {_label(r, compare.rows[-1].number):>9s} {r.mm.n:5d} | "
                       f"{_visible_cells(r.mm, r.px)}")
        red = last_frame_reduction(ev, compare)
        if red is not None:
            out.append(f"last-frame 2D RMSE {100 * red:.1f}% lower than the compared result's")
    return "\n".join(out)


def report_json(ev: Evaluation, compare: Evaluation | None = None) -> dict:
    """What ``usdskin eval --json`` writes."""
    data = ev.to_json()
    if compare is not None:
        data["compare"] = compare.to_json()
        red = last_frame_reduction(ev, compare)
        data["last_frame_px_reduction_vs_compare"] = red
    return data
