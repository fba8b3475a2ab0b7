"""The ``usdskin`` command: ``main(argv) -> int`` over small argument parsers, no logic of its own.

Exit codes: 0 success; 1 internal error (a bug: run with -v and report it); 2 bad usage
or setting; 3 the shot breaks the contract; 4 a plate or texture is missing or
unreadable; 5 the output cannot be written; 130 interrupted (SIGINT/SIGTERM).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import shlex
import signal
import sys
from collections.abc import Sequence

from usdskin._version import __version__
from usdskin.config import PRESETS, RunOptions, parse_assignments, to_assignments
from usdskin.errors import EXIT_INTERNAL, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE, UsageError, UsdSkinError
from usdskin.runs.run_files import WRITTEN, uninterruptible_now

log = logging.getLogger("usdskin")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, like every other usage error
        raise UsageError(f"{self.prog}: {message}")


def _frames(text: str) -> tuple[int, int]:
    try:
        a, b = text.split(":")
        return int(a), int(b)
    except ValueError:
        raise argparse.ArgumentTypeError(f"frames must be A:B (e.g. 1001:1100), got {text!r}") from None


class _ListSettings(argparse.Action):
    """``--list-settings``: print the table of settings and exit, like ``--help``."""

    def __init__(self, option_strings: list[str], dest: str, **kwargs: object) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None) -> None:  # noqa: ANN001
        from usdskin.config import format_table

        print(format_table())
        parser.exit()


def _add_settings(p: argparse.ArgumentParser) -> None:
    """The tracking settings, the same for every command that reads a shot (and baked into
    farm jobs): a preset, the few a user gives often, and every other through ``--set``
    (:mod:`usdskin.config` is the table)."""
    p.add_argument("--frames", type=_frames, metavar="A:B", help="first and last frame, inclusive")
    p.add_argument("--preset", choices=sorted(PRESETS), default="default",
                   help="a named set of settings (default: the shot's own); settings given with it win")
    p.add_argument("--flow", help="optical-flow backend (see `usdskin flows`)")
    p.add_argument("--landmarks-model", metavar="MODEL",
                   help="eyelid-margin model (`usdskin landmarks train`): bound vertices follow its margins")
    p.add_argument("--set", dest="settings", action="append", metavar="NAME=VALUE",
                   help="any other setting (repeatable; `usdskin track --list-settings` lists them)")
    p.add_argument("--prim", action="append", metavar="PATH", help="only this reference mesh (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="usdskin", description="Track skin sliding over a body in plates; write it as USD.")
    p.add_argument("--version", action="version", version=f"usdskin {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    t = sub.add_parser("track", help="track the skin of a shot and write the skin layer")
    t.add_argument("shot", help="shot layer (.usda/.usdc/.usd) following the shot contract")
    t.add_argument("-o", "--output", help="output layer (default: SHOT.skin.usda beside the shot)")
    _add_settings(t)
    t.add_argument("--list-settings", action=_ListSettings,
                   help="print every setting (name, default, range, help) and exit")
    t.add_argument("--preview", metavar="DIR", help="also write QC images of the result into DIR")
    t.add_argument(
        "--resume", action="store_true", help="continue from the checkpoint an interrupted run left"
    )
    t.add_argument(
        "--no-sublayer", action="store_true", help="write a bare overlay without the shot as sublayer"
    )
    t.add_argument("-q", "--quiet", action="store_true", help="no progress, only errors and the summary")
    t.add_argument("-v", "--verbose", action="store_true", help="debug log; tracebacks on errors")

    a = sub.add_parser("assemble", help="stitch the clips of `track-chunk` tasks into the skin layer")
    a.add_argument("shot", help="the shot layer the chunks were tracked from")
    a.add_argument("--clip-dir", required=True, metavar="DIR", help="folder of the chunk clips")
    a.add_argument("-o", "--output", help="output layer (default: SHOT.skin.usda beside the shot)")
    _add_settings(a)
    a.add_argument("--no-sublayer", action="store_true", help="write a bare overlay layer")
    a.add_argument("--lead-in", type=int, metavar="K", help="the chunks' --lead-in (default 8)")
    a.add_argument("-v", "--verbose", action="store_true")

    c = sub.add_parser("track-chunk", help="farm task (`usdskin farm` writes it): track a chunk into a clip")
    c.add_argument("shot", help="shot layer following the shot contract")
    c.add_argument("--chunk", required=True, type=_frames, metavar="A:B",
                   help="track only frames A..B of the shot's range (`usdskin assemble` stitches the chunks)")
    c.add_argument("--clip-dir", required=True, metavar="DIR", help="folder of the chunk clips")
    c.add_argument("--lead-in", type=int, metavar="K",
                   help="frames tracked before A from the body and blended (default 8)")
    c.add_argument("--vectors", metavar="DIR",
                   help="motion-vector cache (`usdskin vectors`) read by prediction flow")
    _add_settings(c)
    c.add_argument("-q", "--quiet", action="store_true", help="only errors and the summary")
    c.add_argument("-v", "--verbose", action="store_true")

    v = sub.add_parser("preview", help="draw a tracked result over its plates, and a contact sheet")
    v.add_argument("result", help="a layer written by `usdskin track`")
    v.add_argument("-o", "--output", metavar="DIR", help="folder for the images (default: RESULT_preview/)")
    v.add_argument("--every", type=int, default=1, metavar="N", help="draw every N-th frame")
    v.add_argument("-v", "--verbose", action="store_true")

    e = sub.add_parser("eval", help="score a tracked result against a ground-truth folder (Table I, plots)")
    e.add_argument("result", help="a layer written by `usdskin track`")
    e.add_argument("truth", help="the shot's truth folder (frames.json, skin_world.npy, ...)")
    e.add_argument("--json", metavar="FILE", help="also write every figure as JSON")
    e.add_argument("--plots", metavar="DIR", help="write error-vs-frame plots and a heat map (PNG)")
    e.add_argument(
        "--compare", metavar="RESULT2",
        help="a second result (e.g. tracked with --set drift_correction=false) to set beside"
    )
    e.add_argument("--prim", metavar="PATH", help="the tracked prim to score (default: found by point count)")
    e.add_argument("--per-frame", action="store_true", help="a row for every frame, not only Table I's")
    e.add_argument("-v", "--verbose", action="store_true")

    mv = sub.add_parser("vectors", help="compute the plate-to-plate flow as EXR motion vectors (a cache)")
    mv.add_argument("shot", help="shot layer following the shot contract")
    mv.add_argument("-o", "--output", required=True, metavar="DIR", help="cache folder (DIR/<flow>.####.exr)")
    mv.add_argument("--chunk", type=_frames, metavar="A:B", help="only these frames (a farm task)")
    _add_settings(mv)
    mv.add_argument("-v", "--verbose", action="store_true")

    fm = sub.add_parser("farm", help="write an Open Job Description job that tracks shots on a farm")
    fm.add_argument("shots", nargs="+", metavar="SHOT", help="shot layers following the shot contract")
    fm.add_argument("-o", "--output", required=True, metavar="JOBDIR",
                    help="job bundle folder: template.yaml, parameter_values.yaml; clips and outputs go here")
    fm.add_argument("--chunk", type=int, metavar="N", help="frames per Track task (default 50)")
    fm.add_argument("--lead-in", type=int, metavar="K", help="frames tracked before each chunk (default 8)")
    _add_settings(fm)
    fm.add_argument("--no-sublayer", action="store_true", help="outputs as bare overlay layers")
    fm.add_argument("-v", "--verbose", action="store_true")
    _landmarks_parser(sub)

    pp = sub.add_parser(
        "plugin-path", help="print the PXR_PLUGINPATH_NAME setting for usdview and other USD tools"
    )
    pp.add_argument("--shell", choices=("sh", "csh", "powershell", "plain"), default="sh")

    fl = sub.add_parser("flows", help="list the optical-flow backends")
    fl.add_argument("-v", "--verbose", action="store_true")

    w = sub.add_parser("warm", help="compile the tracker's kernels into numba's cache, on every core")
    w.add_argument("-j", "--jobs", type=int, metavar="N", help="processes (default: one per core)")
    w.add_argument("-v", "--verbose", action="store_true")
    return p


_LANDMARK_PLATES = ("the shot layer (its plates as `usdskin track` reads them: colour space, lens) "
                    "or a plate path with a frame token (####)")


def _landmarks_parser(sub: argparse._SubParsersAction) -> None:
    lm = sub.add_parser("landmarks", help="eyelid margins: train, predict, annotate from truth, score")
    ls = lm.add_subparsers(dest="landmarks_command", metavar="ACTION", parser_class=_Parser, required=True)
    tr = ls.add_parser("train", help="cross-validate and train the margin regressor (PCA + network)")
    tr.add_argument("annotations", help="annotation JSON (docs/landmarks.md)")
    tr.add_argument("--plates", required=True, metavar="PLATES", help=_LANDMARK_PLATES)
    tr.add_argument("-o", "--output", required=True, metavar="MODEL", help="model file to write (.npz)")
    tr.add_argument("--pca-dims", type=int, default=110, metavar="K", help="PCA dimensions (default 110)")
    tr.add_argument("--hidden", type=int, default=5, metavar="N", help="hidden neurons (default 5)")
    tr.add_argument("--folds", type=int, default=5, metavar="K", help="cross-validation folds (default 5)")
    tr.add_argument("--feature-width", type=int, default=48, metavar="PX",
                    help="crop width after reduction, px (default 48)")
    tr.add_argument("--iterations", type=int, default=2000, metavar="N",
                    help="RPROP iterations (default 2000)")
    tr.add_argument("--restarts", type=int, default=3, metavar="N",
                    help="networks per fit, best kept (default 3)")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--unlabelled", metavar="A-B", help="also fit the PCA on the crops of these frames")
    tr.add_argument("--unlabelled-every", type=int, default=1, metavar="N", help="every N-th of them")
    pr = ls.add_parser("predict", help="predict the margins of a frame range, as annotation JSON")
    pr.add_argument("model", help="a model file written by `usdskin landmarks train`")
    pr.add_argument("--plates", required=True, metavar="PLATES", help=_LANDMARK_PLATES)
    pr.add_argument("--frames", required=True, metavar="A-B", help="first and last frame, inclusive")
    pr.add_argument("-o", "--output", required=True, metavar="OUT.json")
    an = ls.add_parser("annotate", help="an annotation set from a synthetic eye scene's truth folder")
    an.add_argument("truth", help="truth folder with margins.json (python -m usdskin.synthetic, eye-region)")
    an.add_argument("-o", "--output", required=True, metavar="ANNOTATIONS.json")
    an.add_argument("--count", type=int, default=100, metavar="N", help="frames to annotate (default 100)")
    an.add_argument("--frames", metavar="A-B", help="annotate within these frames only")
    ev = ls.add_parser("eval", help="2D RMSE of a tracked result near the true eyelid margins")
    ev.add_argument("result", help="a layer written by `usdskin track`")
    ev.add_argument("truth", help="the shot's truth folder, with margins.json")
    ev.add_argument("--within", type=float, default=3.0, metavar="PX",
                    help="score the vertices this close to a true margin (default 3 px)")
    ev.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    for p in (tr, pr, an, ev):
        p.add_argument("-v", "--verbose", action="store_true")


def main(argv: Sequence[str] | None = None, *, handle_signals: bool = False) -> int:
    """Run the command line; returns the exit code (never raises for user errors).

    ``handle_signals`` (the console script's): SIGINT and SIGTERM end the run like Ctrl-C
    (:func:`interrupt`), installed inside the same ``try`` that turns ``KeyboardInterrupt``
    into exit 130, so that no moment of start-up lets one through as a traceback.
    """
    verbose = False
    WRITTEN.clear()
    try:
        if handle_signals:
            signal.signal(signal.SIGINT, interrupt)
            signal.signal(signal.SIGTERM, interrupt)
        args_list = list(sys.argv[1:] if argv is None else argv)
        verbose = "-v" in args_list or "--verbose" in args_list
        logging.basicConfig(
            level=logging.DEBUG if verbose else logging.INFO,
            format="usdskin: %(message)s",
            stream=sys.stderr,
            force=True,
        )
        args = build_parser().parse_args(args_list)
        if args.command is None:
            build_parser().print_help(sys.stderr)
            return EXIT_USAGE
        return _COMMANDS[args.command](args)
    except SystemExit as exc:  # argparse's --help and --version print, then exit 0
        return exc.code if isinstance(exc.code, int) else EXIT_OK
    except UsdSkinError as exc:
        if verbose:
            log.exception("error")
        print(f"usdskin: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        if WRITTEN:  # it came as the run was finishing, its output already in place
            print(f"usdskin: interrupted after writing {WRITTEN[-1]}", file=sys.stderr)
        else:
            print("usdskin: interrupted; no output was written", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:  # a bug: say so in one line unless asked for more
        if verbose:
            log.exception("internal error")
        print(
            f"usdskin: internal error: {type(exc).__name__}: {exc} (run with -v for a traceback)",
            file=sys.stderr,
        )
        return EXIT_INTERNAL


#: Where an interrupt must wait: numba loads a compiled kernel from its cache on the kernel's
#: first call, through llvmlite's ctypes callbacks. An exception raised inside such a callback
#: is swallowed by ctypes ("Exception ignored on calling ctypes callback function") and LLVM
#: carries on with a half-built object: the run then died of a segmentation fault (exit -11)
#: instead of ending with the one-line message, in 2 of 8 runs of tests/test_signals.py.
_NATIVE_LOADERS = (f"{os.sep}numba{os.sep}", f"{os.sep}llvmlite{os.sep}")
#: Nor inside an import: libraries guard optional imports with ``except BaseException``
#: (trimesh turns a failed import into a placeholder that raises when used) and USD's module
#: loader reports a failed import as a warning and goes on, so a ``KeyboardInterrupt`` raised
#: there was swallowed and the run went on to write its output (exit 0), or half-imported
#: modules failed later; Python runs every import, nested ones too, in these frames.
_IMPORT_MACHINERY = ("<frozen importlib._bootstrap>", "<frozen importlib._bootstrap_external>")

#: Seconds between tries to deliver an interrupt that had to wait.
INTERRUPT_RETRY_S = 0.02


def in_native_loader(frame) -> bool:
    """Whether the Python frame ``frame`` (or one of its callers) is numba's or llvmlite's."""
    while frame is not None:
        if any(part in frame.f_code.co_filename for part in _NATIVE_LOADERS):
            return True
        frame = frame.f_back
    return False


def must_wait(frame) -> bool:
    """Whether an interrupt arriving in ``frame`` must wait: inside numba's loader, inside an
    import, or while a run renames its files into place (:func:`usdskin.runs.run_files.uninterruptible`)."""
    if uninterruptible_now():
        return True
    while frame is not None:
        name = frame.f_code.co_filename
        if name in _IMPORT_MACHINERY or any(part in name for part in _NATIVE_LOADERS):
            return True
        frame = frame.f_back
    return False


def interrupt(signum: int, frame) -> None:
    """SIGINT and SIGTERM handler: end the run like Ctrl-C (``KeyboardInterrupt``), except where
    it :func:`must_wait`; there the signal is sent again in :data:`INTERRUPT_RETRY_S` seconds
    (and again, until it is out)."""
    if must_wait(frame):
        import threading

        retry = threading.Timer(INTERRUPT_RETRY_S, os.kill, (os.getpid(), signum))
        retry.daemon = True
        retry.start()
        return
    raise KeyboardInterrupt


#: The thread pools of numpy's BLAS (OpenBLAS, MKL) and of OpenMP, sized by the variables that
#: each reads once, when it is loaded.
_POOL_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def size_thread_pools() -> None:
    """Size the BLAS and OpenMP thread pools to the cores this process may run on, unless the
    environment already does. Their default is every core of the machine, whatever ``taskset``
    or a farm's CPU limit allows: a process pinned to one core then has idle pool threads
    spinning against its own, about 1.2 s CPU in a 2-frame farm task of the oscillation shot
    (5.4 s against 4.1 s; docs/farm.md). Called before numpy is imported."""
    if not hasattr(os, "sched_getaffinity"):
        return
    cores = str(len(os.sched_getaffinity(0)))
    for name in _POOL_VARIABLES:
        os.environ.setdefault(name, cores)


def main_entry() -> None:
    """Console-script entry: SIGINT and SIGTERM end the run like Ctrl-C, cleaning up temporary
    files (:func:`interrupt`); once the command has returned they are ignored, so that a signal
    in the last moments cannot turn a finished run into a traceback or a kill."""
    size_thread_pools()
    try:
        code = main(handle_signals=True)
    except KeyboardInterrupt:  # between main's own handlers and here
        print("usdskin: interrupted", file=sys.stderr)
        code = EXIT_INTERRUPTED
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if code == EXIT_INTERRUPTED:
        # Native libraries interrupted mid-call (interrupt() keeps the signal out of numba's
        # loader, but not out of every library) can leave half-built objects that complain from
        # their finalisers at interpreter exit, after the one-line message. The run's own
        # clean-up has already run as the interrupt unwound, so leave without finalisers.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


# ------------------------------------------------------------------- commands
def _settings(args: argparse.Namespace, *, run: bool = False) -> tuple[dict[str, object], RunOptions]:
    """The ``TrackingConfig`` overrides of the command line (its preset, then ``--set``, then
    the direct flags) and, for ``track`` (``run``), its run options."""
    given, options = parse_assignments(args.settings)
    if options and not run:
        raise UsageError(f"usdskin {args.command}: --set {next(iter(options))} is an option of "
                         "`usdskin track` only")
    overrides = dict(PRESETS[args.preset])
    overrides.update(given)
    direct = dict(flow=args.flow, frame_range=args.frames, landmarks_model=args.landmarks_model)
    overrides.update({k: v for k, v in direct.items() if v is not None})
    return overrides, RunOptions(**options)  # type: ignore[arg-type]


def _cmd_track(args: argparse.Namespace) -> int:
    from usdskin.pipeline import track_shot
    from usdskin.runs.progress import Progress

    overrides, options = _settings(args, run=True)
    bars: dict[str, Progress] = {}

    def on_frame(prim: str, done: int, total: int, res) -> None:
        bar = bars.get(prim)
        if bar is None:
            bar = bars[prim] = Progress(total, prim, enabled=not args.quiet)
        bar.update(done, f"correction {res.mean_correction:.2f} px" if done > 1 else "")

    summary = track_shot(
        args.shot,
        args.output,
        prims=args.prim,
        overrides=overrides,
        sublayer=not args.no_sublayer,
        on_frame=on_frame,
        checkpoint_every=options.checkpoint_every,
        resume=args.resume,
        clip_frames=options.clip_frames,
        vectors=options.vectors,
    )
    for r in summary.requests:
        spf = r.seconds / max(1, r.frames)
        print(
            f"{r.output_prim}: {r.frames} frames, {spf:.3f} s/frame, correction mean "
            f"{r.mean_correction_px:.3f} px, max {r.max_correction_px:.3f} px, "
            f"{100 * r.visible_fraction:.1f}% of vertices tracked"
        )
        if r.flagged:
            log.warning(
                "warning: %s: %d of %d frames flagged, %d of them followed the body (see the warnings "
                "above; skinTracking:confidence holds every frame's confidence)",
                r.output_prim, len(r.flagged), r.frames, len(r.fell_back),
            )
    print(f"wrote {summary.output}")
    if args.preview:
        from usdskin.evaluation.preview import write_preview

        write_preview(summary.output, args.preview)
        print(f"wrote previews to {args.preview}")
    return EXIT_OK


def _cmd_track_chunk(args: argparse.Namespace) -> int:
    from usdskin.pipeline import DEFAULT_LEAD_IN, track_chunk

    overrides, _ = _settings(args)
    done = track_chunk(args.shot, args.clip_dir, args.chunk, prims=args.prim, overrides=overrides,
                       lead_in=DEFAULT_LEAD_IN if args.lead_in is None else args.lead_in,
                       vectors=args.vectors)
    for c in done:
        how = "reused" if c.reused else f"{c.seconds / max(1, c.frames):.3f} s/frame"
        print(f"{c.prim}: {c.frames} frames ({how}) in {c.clip}")
    return EXIT_OK


def _cmd_vectors(args: argparse.Namespace) -> int:
    from usdskin.pipeline import shot_vectors

    done, reused = shot_vectors(args.shot, args.output, args.chunk, prims=args.prim,
                                overrides=_settings(args)[0])
    print(f"{done} motion-vector frames computed, {reused} reused, in {args.output}")
    return EXIT_OK


def _cmd_assemble(args: argparse.Namespace) -> int:
    from usdskin.farm.assemble import assemble_shot
    from usdskin.runs.run_record import DEFAULT_LEAD_IN

    summary = assemble_shot(args.shot, args.clip_dir, args.output, prims=args.prim,
                            overrides=_settings(args)[0],
                            lead_in=DEFAULT_LEAD_IN if args.lead_in is None else args.lead_in,
                            sublayer=not args.no_sublayer)
    for r in summary.requests:
        print(f"{r.output_prim}: {r.frames} frames stitched")
    print(f"wrote {summary.output}")
    return EXIT_OK


def _settings_argv(overrides: dict[str, object], prims: list[str] | None) -> list[str]:
    """The resolved settings (the preset applied) as the job's ``--set`` arguments, so every
    task of a farm job tracks with exactly the settings ``usdskin farm`` was given."""
    argv: list[str] = []
    for item in to_assignments(overrides):
        argv += ["--set", item]
    for prim in prims or []:
        argv += ["--prim", prim]
    return argv


def _cmd_farm(args: argparse.Namespace) -> int:
    from usdskin.farm.job import (
        DEFAULT_CHUNK,
        FarmShot,
        build_template,
        check_job_folder,
        check_shot,
        copy_path,
        work_names,
        write_bundle,
    )
    from usdskin.runs.run_files import remove_if_empty
    from usdskin.runs.run_record import DEFAULT_LEAD_IN

    chunk = DEFAULT_CHUNK if args.chunk is None else args.chunk
    lead_in = DEFAULT_LEAD_IN if args.lead_in is None else args.lead_in
    if chunk < 1 or lead_in < 0:
        raise UsageError(f"usdskin farm: --chunk must be >= 1 and --lead-in >= 0, got {chunk}, {lead_in}")
    overrides, _ = _settings(args)
    if overrides.get("landmarks_model"):
        overrides["landmarks_model"] = os.path.abspath(str(overrides["landmarks_model"]))
    job_dir = check_job_folder(args.output)
    made = not os.path.isdir(job_dir)
    shots: list[FarmShot] = []  # each task opens the shot's crate copy (usdskin.usd.shot_copy)
    new_copies: list[str] = []
    try:
        for path, work in zip(args.shots, work_names(args.shots), strict=True):
            dest = copy_path(job_dir, work)
            if not os.path.exists(dest):
                new_copies.append(dest)
            first, last = check_shot(path, prims=args.prim, overrides=overrides, copy_to=dest)
            shots.append(FarmShot(dest, work, first, last))
        template = build_template(shots, chunk, _settings_argv(overrides, args.prim), lead_in,
                                  ["--no-sublayer"] if args.no_sublayer else [],
                                  vectors=overrides.get("prediction") == "flow")
        tasks = write_bundle(job_dir, template)
    except BaseException:  # no copy left behind by a job that was not written
        for dest in new_copies:
            with contextlib.suppress(OSError):
                os.remove(dest)
            remove_if_empty(os.path.dirname(dest))
        if made:
            remove_if_empty(job_dir)
        raise
    template_path = os.path.join(args.output, "template.yaml")
    print(f"wrote {template_path}: {len(shots)} shots, {tasks} tasks "
          f"(run it here with `openjd run {shlex.quote(template_path)} --step Assemble --run-dependencies`)")
    return EXIT_OK


def _cmd_preview(args: argparse.Namespace) -> int:
    from usdskin.evaluation.preview import write_preview

    out = args.output or args.result.rsplit(".", 1)[0] + "_preview"
    sheet = write_preview(args.result, out, every=args.every)
    print(f"wrote previews to {out} (contact sheet {sheet})")
    return EXIT_OK


def _cmd_eval(args: argparse.Namespace) -> int:
    from usdskin.evaluation.report import format_report, report_json
    from usdskin.evaluation.scoring import Truth, evaluate, write_json

    truth = Truth.load(args.truth)
    result = evaluate(args.result, args.truth, args.prim, truth=truth)
    compare = evaluate(args.compare, args.truth, args.prim, truth=truth) if args.compare else None
    print(format_report(result, compare, per_frame=args.per_frame))
    if args.json:
        write_json(args.json, report_json(result, compare))
        print(f"wrote {args.json}")
    if args.plots:
        from usdskin.evaluation.plots import write_plots

        paths = write_plots(result, truth, args.plots, compare)
        print(f"wrote {len(paths)} plots to {args.plots}")
    return EXIT_OK


def _cmd_plugin_path(args: argparse.Namespace) -> int:
    from usdskin.usd.schema import plugin_path_setting

    print(plugin_path_setting(args.shell))
    return EXIT_OK


def _cmd_flows(args: argparse.Namespace) -> int:
    from usdskin.flow import available

    for name in available():
        print(name)
    return EXIT_OK


def _cmd_warm(args: argparse.Namespace) -> int:
    import time

    from usdskin.runs.kernel_cache import stamp_path, warm

    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs must be 1 or more, got {args.jobs}")
    start = time.perf_counter()
    count, cpu = warm(args.jobs)
    if count:
        log.info("%d kernels compiled or loaded in %.1f s (%.1f s CPU)", count, time.perf_counter() - start,
                 cpu)
    else:
        log.info("kernels already in the cache for this install and CPU (%s); nothing compiled or loaded",
                 stamp_path())
    return EXIT_OK


def _cmd_landmarks(args: argparse.Namespace) -> int:
    from usdskin.landmarks import commands

    if args.landmarks_command == "train":
        from usdskin.landmarks.model import TrainSettings

        settings = TrainSettings(pca_dims=args.pca_dims, hidden=args.hidden, feature_width=args.feature_width,
                                 iterations=args.iterations, restarts=args.restarts, folds=args.folds,
                                 seed=args.seed)
        unlabelled = commands.parse_range(args.unlabelled) if args.unlabelled else None
        commands.train(args.annotations, args.plates, args.output, settings, unlabelled,
                       args.unlabelled_every)
    elif args.landmarks_command == "predict":
        commands.predict(args.model, args.plates, commands.parse_range(args.frames), args.output)
    elif args.landmarks_command == "annotate":
        frames = commands.parse_range(args.frames) if args.frames else None
        commands.annotate(args.truth, args.output, args.count, frames)
    else:
        from usdskin.landmarks.margin_eval import evaluate_margins, format_margins

        report = evaluate_margins(args.result, args.truth, args.within)
        print(format_margins(report))
        if args.json:
            from usdskin.evaluation.scoring import write_json

            write_json(args.json, report)
            print(f"wrote {args.json}")
    return EXIT_OK


_COMMANDS = {
    "landmarks": _cmd_landmarks,
    "track": _cmd_track,
    "track-chunk": _cmd_track_chunk,
    "assemble": _cmd_assemble,
    "farm": _cmd_farm,
    "vectors": _cmd_vectors,
    "preview": _cmd_preview,
    "eval": _cmd_eval,
    "plugin-path": _cmd_plugin_path,
    "flows": _cmd_flows,
    "warm": _cmd_warm,
}


if __name__ == "__main__":
    main_entry()
