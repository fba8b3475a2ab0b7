"""Farm benchmark (issue 6) and flat-memory check (issue 4). Plain Python, no services.

    # the job with 2 concurrent workers against single-process `usdskin track`, and the
    # 2D RMSE of both against truth at every frame
    python benchmarks/farm.py job --shot OUT/long200 --workers 2 --chunk 50

    # peak RSS of `usdskin track` over the first 100 frames and over all 1000
    python benchmarks/farm.py memory --shot OUT/mem1000

    # start-up: an empty numba cache, the same after `usdskin warm`, a warm cache
    python benchmarks/farm.py cold [--shot SHOT --frames A:B]

    # chunked runs at lead-ins 2, 4, 8 against the single process (the bundled example)
    python benchmarks/farm.py lead-in

A shot folder holds ``shot/shot.usda`` and ``truth/`` as the generator writes them, e.g.
``python -m usdskin.synthetic --preset long --frames 200 --renderer raycast --out OUT/long200``
(docs/farm.md has the exact commands behind the published figures).

Every run is a separate process (the installed ``usdskin`` and ``openjd`` scripts), timed by
wall clock; peak RSS is each process's own ``ru_maxrss`` (``os.wait4``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time


def _tool(name: str) -> str:
    found = shutil.which(name, path=os.path.dirname(sys.executable)) or shutil.which(name)
    if not found:
        sys.exit(f"farm.py: {name} not found (pip install -e '.[test]')")
    return found


def _wait(proc: subprocess.Popen, argv: list[str]) -> tuple[float, float]:
    """Wait for ``proc``; returns (CPU seconds of it and its children, peak RSS in MiB)."""
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        err = proc.stderr.read().decode() if proc.stderr else ""
        sys.exit(f"farm.py: {' '.join(argv)} failed:\n{err}")
    return usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024.0


def _run(argv: list[str], env: dict[str, str] | None = None) -> tuple[float, float, float]:
    """Run a process to the end; returns (wall seconds, CPU seconds, peak RSS in MiB)."""
    start = time.perf_counter()
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    cpu, rss = _wait(proc, argv)
    return time.perf_counter() - start, cpu, rss


def _rmse(result: str, truth: str, json_path: str) -> list[tuple[int, float]]:
    _run([_tool("usdskin"), "eval", result, truth, "--json", json_path])
    with open(json_path, encoding="utf-8") as fh:
        return [(r["frame"], r["px"]["rmse"]) for r in json.load(fh)["frames"]]


def cmd_job(args: argparse.Namespace) -> None:
    shot = os.path.join(args.shot, "shot", "shot.usda")
    truth = os.path.join(args.shot, "truth")
    work = tempfile.mkdtemp(prefix="usdskin-farm-bench-", dir=args.work)
    env = {**os.environ, "PATH": os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"]}
    usdskin, openjd = _tool("usdskin"), _tool("openjd")
    extra = args.track_args.split() if args.track_args else []

    single = os.path.join(work, "single.usda")
    wall_single, cpu_single, rss_single = _run([usdskin, "track", shot, "-o", single, "-q", *extra])
    print(f"single process: {wall_single:.1f} s wall, {cpu_single:.1f} s CPU, peak RSS {rss_single:.0f} MiB",
          flush=True)

    job = os.path.join(work, "job")
    start = time.perf_counter()
    worker_cpu = [0.0] * args.workers
    _run([usdskin, "farm", shot, "-o", job, "--chunk", str(args.chunk), "--lead-in", str(args.lead_in),
          *extra])
    with open(os.path.join(job, "template.yaml"), encoding="utf-8") as fh:
        import yaml

        steps = yaml.safe_load(fh)["steps"]
    template = os.path.join(job, "template.yaml")
    for step in steps[:-1]:  # Vectors (if any) and Track: tasks dealt round-robin to the workers
        defs = step["parameterSpace"]["taskParameterDefinitions"]
        tasks = [dict(zip([d["name"] for d in defs], vals, strict=True))
                 for vals in zip(*[d["range"] for d in defs], strict=True)]
        shares = [tasks[i::args.workers] for i in range(args.workers)]
        session = [openjd, "run", template, "--step", step["name"], "--tasks"]
        procs = [subprocess.Popen([*session, json.dumps(share)], env=env, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.PIPE)
                 for share in shares if share]
        for i, p in enumerate(procs):
            worker_cpu[i] += _wait(p, session)[0]
    assemble = [openjd, "run", template, "--step", "Assemble", "--no-run-dependencies"]
    _, cpu_assemble, _ = _run(assemble, env=env)
    wall_farm = time.perf_counter() - start
    print(f"farm CPU seconds per worker session: {', '.join(f'{c:.1f}' for c in worker_cpu)}; assemble "
          f"{cpu_assemble:.1f}; on {args.workers} idle cores the job would take about "
          f"{max(worker_cpu) + cpu_assemble:.1f} s = {(max(worker_cpu) + cpu_assemble) / cpu_single:.2f}x "
          f"the single process's {cpu_single:.1f} CPU s", flush=True)
    farm = os.path.join(job, "shot", "shot.skin.usda")
    print(f"farm job, {args.workers} workers, chunk {args.chunk}, lead-in {args.lead_in}: "
          f"{wall_farm:.1f} s wall ({wall_farm / wall_single:.2f}x single)", flush=True)

    a = _rmse(single, truth, os.path.join(work, "single.json"))
    b = _rmse(farm, truth, os.path.join(work, "farm.json"))
    print("frame  single_px  farm_px   diff_px")
    for (f, x), (_, y) in zip(a, b, strict=True):
        print(f"{f:5d}  {x:9.3f}  {y:7.3f}  {y - x:+8.3f}")
    worst = max(abs(y - x) for (_, x), (_, y) in zip(a, b, strict=True))
    print(f"summary: wall {wall_farm:.1f} s vs {wall_single:.1f} s = {wall_farm / wall_single:.2f}x "
          f"(target <= 0.65x); worst per-frame 2D RMSE difference {worst:.3f} px (target <= 0.05 px); "
          f"mean 2D RMSE single {sum(x for _, x in a) / len(a):.3f} px, "
          f"farm {sum(y for _, y in b) / len(b):.3f} px")
    print(f"outputs kept in {work}")


def cmd_memory(args: argparse.Namespace) -> None:
    shot = os.path.join(args.shot, "shot", "shot.usda")
    work = tempfile.mkdtemp(prefix="usdskin-mem-bench-", dir=args.work)
    usdskin = _tool("usdskin")
    from pxr import Usd

    stage = Usd.Stage.Open(shot)
    first, last = int(stage.GetStartTimeCode()), int(stage.GetEndTimeCode())
    rows = []
    clip = args.clip_frames
    for label, frames in (("short", args.short), ("long", last - first + 1)):
        out = os.path.join(work, f"{label}.usda")
        argv = [usdskin, "track", shot, "-o", out, "-q", "--frames", f"{first}:{first + frames - 1}",
                "--set", f"clip_frames={clip}", "--set", f"checkpoint_every={args.checkpoint_every}"]
        wall, _, rss = _run(argv)
        rows.append((frames, rss, wall))
        print(f"{frames:5d} frames, --clip-frames {clip}: peak RSS {rss:.0f} MiB, {wall:.0f} s wall",
              flush=True)
    (n0, r0, _), (n1, r1, _) = rows
    print(f"summary: peak RSS {n1} frames / {n0} frames = {r1 / r0:.3f} (target <= 1.10)")


def cmd_cold(args: argparse.Namespace) -> None:
    """A run with an empty numba cache, the same after ``usdskin warm``, and a warm run, side by side."""
    work = tempfile.mkdtemp(prefix="usdskin-cold-bench-", dir=args.work)
    usdskin = _tool("usdskin")
    track = [usdskin, "track", args.shot, "-o", os.path.join(work, "out.usda"), "-q"]
    if args.frames:
        track += ["--frames", args.frames]
    warm = [usdskin, "warm", *(["--jobs", str(args.jobs)] if args.jobs else [])]
    rows = []
    for label, cache, steps in (("cold: track, empty cache", "a", [track]),
                                ("cold: warm, then track", "b", [warm, track]),
                                ("warm: track again", "b", [track])):
        env = {**os.environ, "NUMBA_CACHE_DIR": os.path.join(work, cache)}
        times = [_run(argv, env=env)[:2] for argv in steps]
        rows.append((label, [t[0] for t in times], [t[1] for t in times]))
    warm_wall, warm_cpu = rows[-1][1][0], rows[-1][2][0]
    print("run                         wall s (steps)          CPU s (steps)         over warm: wall  CPU")
    for label, walls, cpus in rows:
        steps = " + ".join(f"{w:.1f}" for w in walls), " + ".join(f"{c:.1f}" for c in cpus)
        print(f"{label:27s} {sum(walls):6.1f} ({steps[0]:12s}) {sum(cpus):6.1f} ({steps[1]:12s})"
              f"     {sum(walls) - warm_wall:+6.1f} {sum(cpus) - warm_cpu:+6.1f}", flush=True)


def cmd_lead_in(args: argparse.Namespace) -> None:
    """Each lead-in of ``--lead-ins``: the shot's chunks tracked one after another and
    assembled, its per-frame 2D RMSE against truth beside the single process's."""
    truth = args.truth
    work = tempfile.mkdtemp(prefix="usdskin-leadin-bench-", dir=args.work)
    usdskin = _tool("usdskin")
    single = os.path.join(work, "single.usda")
    _run([usdskin, "track", args.shot, "-o", single, "-q"])
    ref = _rmse(single, truth, os.path.join(work, "single.json"))
    first, last = ref[0][0], ref[-1][0]
    starts = [a for a in range(first, last + 1, args.chunk)][1:]
    print(f"lead-in  worst |diff| px  at frame  worst in a chunk's first {args.chunk} frames   mean px "
          f"(single {sum(x for _, x in ref) / len(ref):.3f})  chunk CPU s", flush=True)
    for k in args.lead_ins:
        clips = os.path.join(work, f"clips{k}")
        cpu = 0.0
        for a in range(first, last + 1, args.chunk):
            b = min(a + args.chunk - 1, last)
            cpu += _run([usdskin, "track-chunk", args.shot, "--chunk", f"{a}:{b}", "--clip-dir", clips,
                         "--lead-in", str(k), "-q"])[1]
        out = os.path.join(work, f"farm{k}.usda")
        _run([usdskin, "assemble", args.shot, "--clip-dir", clips, "-o", out, "--lead-in", str(k)])
        got = _rmse(out, truth, os.path.join(work, f"farm{k}.json"))
        diffs = [(abs(y - x), f) for (f, x), (_, y) in zip(ref, got, strict=True)]
        worst, at = max(diffs)
        restart = max(d for d, f in diffs if any(s <= f < s + args.chunk for s in starts))
        print(f"{k:7d}  {worst:13.3f}  {at:9d}  {restart:41.3f}   {sum(y for _, y in got) / len(got):7.3f}"
              f"  {cpu:24.1f}", flush=True)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    j = sub.add_parser("job", help="farm job with N workers vs single-process, wall time and 2D RMSE")
    j.add_argument("--shot", required=True, help="folder with shot/shot.usda and truth/")
    j.add_argument("--workers", type=int, default=2)
    j.add_argument("--chunk", type=int, default=50)
    j.add_argument("--lead-in", type=int, default=8)
    j.add_argument("--track-args", default="", help="extra tracking flags for both runs, one string")
    j.add_argument("--work", default=None, help="scratch folder (default: the system temp)")
    m = sub.add_parser("memory", help="peak RSS of a short and a long `usdskin track`")
    m.add_argument("--shot", required=True, help="folder with shot/shot.usda")
    m.add_argument("--short", type=int, default=100, help="frames of the short run")
    m.add_argument("--clip-frames", type=int, default=100)
    m.add_argument("--checkpoint-every", type=int, default=25)
    m.add_argument("--work", default=None)
    example = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "studio_examples",
                           "finger")
    c = sub.add_parser("cold", help="start-up with an empty numba cache, after `usdskin warm`, and warm")
    c.add_argument("--shot", default=os.path.join(example, "shot", "shot.usda"), help="a shot layer")
    c.add_argument("--frames", default=None, metavar="A:B", help="frames to track (default: all)")
    c.add_argument("--jobs", type=int, default=None, help="usdskin warm --jobs (default: one per core)")
    c.add_argument("--work", default=None)
    li = sub.add_parser("lead-in", help="chunked runs' 2D RMSE at several lead-ins beside the single run")
    li.add_argument("--shot", default=os.path.join(example, "shot", "shot.usda"), help="a shot layer")
    li.add_argument("--truth", default=os.path.join(example, "truth"), help="its truth folder")
    li.add_argument("--chunk", type=int, default=6)
    li.add_argument("--lead-ins", type=int, nargs="+", default=[2, 4, 8])
    li.add_argument("--work", default=None)
    args = ap.parse_args(argv)
    {"job": cmd_job, "memory": cmd_memory, "cold": cmd_cold, "lead-in": cmd_lead_in}[args.cmd](args)


if __name__ == "__main__":
    main()
