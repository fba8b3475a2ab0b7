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

    # the critical path: each Track task alone on one core in its own `openjd run` session,
    # then Assemble, against `usdskin track` on the same core; and the 2D RMSE per frame
    python benchmarks/farm.py critical-path --shot OUT/osc240 --chunks 4

    # a large job: `usdskin farm` of one 2,000-frame shot in 40 chunks and of 20 shots, its
    # tasks run one after another, `assemble` of 40 chunks (time, peak RSS against 10 chunks)
    # and opening the assembled layer, beside the single process's run of the shot
    python benchmarks/farm.py large --shot OUT/long2000 --chunks 40 --shots 20

    # items 1-4 of issue 18 in one table (runs cold, critical-path and large)
    python benchmarks/farm.py table --critical-shot OUT/osc240 --large-shot OUT/long2000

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
        print(f"{frames:5d} frames, clip_frames={clip}: peak RSS {rss:.0f} MiB, {wall:.0f} s wall",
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


def _frame_range(shot: str) -> tuple[int, int]:
    from pxr import Usd

    stage = Usd.Stage.Open(shot)
    return int(stage.GetStartTimeCode()), int(stage.GetEndTimeCode())


def _template_tasks(template: str, step: str) -> list[dict[str, str]]:
    import yaml

    with open(template, encoding="utf-8") as fh:
        steps = {s["name"]: s for s in yaml.safe_load(fh)["steps"]}
    defs = steps[step]["parameterSpace"]["taskParameterDefinitions"]
    return [dict(zip([d["name"] for d in defs], vals, strict=True))
            for vals in zip(*[d["range"] for d in defs], strict=True)]


def _openjd_env() -> dict[str, str]:
    return {**os.environ, "PATH": os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"]}


#: One row of the table: (issue item, what, farm figure, single-process figure, target, met).
Row = tuple[str, str, str, str, str, str]


def critical_path(shot_dir: str, chunks: int, lead_in: int, core: int, work: str) -> list[Row]:
    """Each Track task alone on core ``core`` in its own ``openjd run`` session (what a
    fresh farm session pays: openjd's start, the step environment's ``usdskin warm``, the
    task), then the Assemble session, against ``usdskin track`` on the same core."""
    shot, truth = os.path.join(shot_dir, "shot", "shot.usda"), os.path.join(shot_dir, "truth")
    usdskin, openjd, env = _tool("usdskin"), _tool("openjd"), _openjd_env()
    pin = ["taskset", "-c", str(core)]
    first, last = _frame_range(shot)
    size = -(-(last - first + 1) // chunks)
    single = os.path.join(work, "single.usda")
    wall_s, cpu_s, _ = _run([*pin, usdskin, "track", shot, "-o", single, "-q"])
    print(f"single process on core {core}: {wall_s:.1f} s wall, {cpu_s:.1f} s CPU", flush=True)
    job = os.path.join(work, "job")
    wall_farm, cpu_farm, _ = _run([usdskin, "farm", shot, "-o", job, "--chunk", str(size),
                                   "--lead-in", str(lead_in)])
    template = os.path.join(job, "template.yaml")
    tasks = []
    for task in _template_tasks(template, "Track"):
        session = [*pin, openjd, "run", template, "--step", "Track", "--tasks", json.dumps([task])]
        w, c, _ = _run(session, env=env)
        tasks.append((task["Frames"], w, c))
        print(f"  Track {task['Frames']}: {w:.1f} s wall, {c:.1f} s CPU", flush=True)
    wall_a, cpu_a, _ = _run([*pin, openjd, "run", template, "--step", "Assemble", "--no-run-dependencies"],
                            env=env)
    print(f"  Assemble: {wall_a:.1f} s wall, {cpu_a:.1f} s CPU", flush=True)
    crit_wall = max(w for _, w, _ in tasks) + wall_a
    crit_cpu = max(c for _, _, c in tasks) + cpu_a
    work_name = _template_tasks(template, "Track")[0]["Work"]
    farm = os.path.join(job, work_name, f"{work_name}.skin.usda")
    a = _rmse(single, truth, os.path.join(work, "single.json"))
    b = _rmse(farm, truth, os.path.join(work, "farm.json"))
    diffs = [(y - x, f) for (f, x), (_, y) in zip(a, b, strict=True)]
    worse, worse_at = max(diffs)
    better, better_at = min(diffs)
    worst = max(abs(worse), abs(better))
    n = last - first + 1
    return [
        ("3", f"critical path, {n} frames in {len(tasks)} chunks, lead-in {lead_in}, one core: slowest "
              "Track session + Assemble session, wall s", f"{crit_wall:.1f}", f"{wall_s:.1f}", "<= 0.40x",
         f"{crit_wall / wall_s:.2f}x {'met' if crit_wall <= 0.40 * wall_s else 'missed'}"),
        ("3", "the same, CPU s", f"{crit_cpu:.1f}", f"{cpu_s:.1f}", "<= 0.40x",
         f"{crit_cpu / cpu_s:.2f}x {'met' if crit_cpu <= 0.40 * cpu_s else 'missed'}"),
        ("3", "each Track session wall s (CPU s); Assemble",
         ", ".join(f"{w:.1f} ({c:.1f})" for _, w, c in tasks) + f"; {wall_a:.1f} ({cpu_a:.1f})", "", "", ""),
        ("3", "per-frame 2D RMSE, farm minus single: worst worse (frame), worst better (frame)",
         f"{worse:+.3f} ({worse_at}), {better:+.3f} ({better_at})", "0", "|diff| <= 0.05 px",
         "met" if worst <= 0.05 else "missed"),
        ("3", "mean 2D RMSE px", f"{sum(y for _, y in b) / len(b):.3f}",
         f"{sum(x for _, x in a) / len(a):.3f}", "", ""),
        ("2", "usdskin farm of this shot (check, crate copy, bundle), wall s (CPU s)",
         f"{wall_farm:.1f} ({cpu_farm:.1f})", "", "", ""),
    ]


STAGE_KEYS = ("import", "open shot", "set-up", "frames and clip", "task")


def task_costs(shot: str, chunk: str, lead_in: int, work: str) -> dict[str, float]:
    """CPU seconds of one Track task's stages, in a fresh process: imports, opening the shot
    (``read_requests``), set-up (cameras, body, texture, refinement, tracker: ``_setup``),
    the frames, the task in all."""
    script = f"""
import json, time
t0 = time.process_time()
import usdskin.pipeline as p
t1 = time.process_time()
spent = {{"read": 0.0, "setup": 0.0}}
def wrap(name, fn):
    def inner(*a, **k):
        s = time.process_time()
        try:
            return fn(*a, **k)
        finally:
            spent[name] += time.process_time() - s
    return inner
p.read_requests = wrap("read", p.read_requests)
p._setup = wrap("setup", p._setup)
a, b = (int(x) for x in {chunk!r}.split(":"))
p.track_chunk({shot!r}, {os.path.join(work, 'clips-costs')!r}, (a, b), lead_in={lead_in})
t2 = time.process_time()
print(json.dumps({{"import": t1 - t0, "open shot": spent["read"], "set-up": spent["setup"],
                   "frames and clip": t2 - t1 - spent["read"] - spent["setup"], "task": t2 - t0}}))
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    shutil.rmtree(os.path.join(work, "clips-costs"), ignore_errors=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def cmd_critical_path(args: argparse.Namespace) -> None:
    work = tempfile.mkdtemp(prefix="usdskin-critical-", dir=args.work)
    rows = critical_path(args.shot, args.chunks, args.lead_in, args.core, work)
    _print_table(rows)
    print(f"outputs kept in {work}")


def _copy_shot_folder(src: str, dest: str) -> str:
    """Another shot: ``src``'s shot layer hard-linked into ``dest`` (another path, so USD and
    ``usdskin farm`` open and parse it apart), its plates and texture folders linked (the
    layer's relative asset paths then resolve as in ``src``)."""
    os.makedirs(os.path.join(dest, "shot"))
    for name in os.listdir(os.path.join(src, "shot")):
        a, b = os.path.join(src, "shot", name), os.path.join(dest, "shot", name)
        if os.path.isdir(a):
            os.symlink(a, b)
        else:
            try:
                os.link(a, b)
            except OSError:
                shutil.copy2(a, b)
    return os.path.join(dest, "shot", "shot.usda")


def large(shot_dir: str, chunks: int, shots: int, small: int, lead_in: int, work: str) -> list[Row]:
    """``usdskin farm`` of one long shot in ``chunks`` chunks and of ``shots`` shots; the
    shot's Track tasks run one after another as separate ``usdskin track`` processes (the
    command each task runs); ``assemble`` of them (time and peak RSS) against ``assemble`` of
    ``small`` chunks of the same size; opening the assembled layer; beside the single process
    on the same shot."""
    shot = os.path.join(shot_dir, "shot", "shot.usda")
    usdskin = _tool("usdskin")
    first, last = _frame_range(shot)
    n = last - first + 1
    size = -(-n // chunks)
    single = os.path.join(work, "single.usda")
    wall_s, cpu_s, rss_s = _run([usdskin, "track", shot, "-o", single, "-q"])
    print(f"single process: {wall_s:.1f} s wall, {cpu_s:.1f} s CPU", flush=True)
    job = os.path.join(work, "job")
    wall_f, cpu_f, _ = _run([usdskin, "farm", shot, "-o", job, "--chunk", str(size),
                             "--lead-in", str(lead_in)])
    many = [shot] + [_copy_shot_folder(shot_dir, os.path.join(work, f"shots/{i:02d}"))
                     for i in range(1, shots)]
    wall_m, cpu_m, _ = _run([usdskin, "farm", *many, "-o", os.path.join(work, "job20"), "--chunk", str(size),
                             "--lead-in", str(lead_in)])
    print(f"farm: 1 shot {wall_f:.1f} s, {shots} shots {wall_m:.1f} s", flush=True)
    template = os.path.join(job, "template.yaml")
    task_times = []
    clips = None
    for task in _template_tasks(template, "Track"):
        clips = os.path.join(job, task["Work"], "clips")
        w, c, _ = _run([usdskin, "track-chunk", task["Shot"], "--chunk", task["Frames"], "--clip-dir", clips,
                        "--lead-in", str(lead_in), "--quiet"])
        task_times.append((w, c))
    copy = task["Shot"]
    print(f"{len(task_times)} Track tasks: slowest {max(w for w, _ in task_times):.1f} s wall", flush=True)

    def assemble(shot_path: str, clip_dir: str, out: str, frames: str | None) -> tuple[float, float, float]:
        extra = ["--frames", frames] if frames else []
        return _run([usdskin, "assemble", shot_path, "--clip-dir", clip_dir, "-o", out,
                     "--lead-in", str(lead_in), *extra])

    out = os.path.join(job, "out", "shot.skin.usda")
    os.makedirs(os.path.dirname(out))
    wall_a, cpu_a, rss_a = assemble(copy, clips, out, None)
    # the same chunk size, fewer chunks: the first `small` chunks' frames as their own run
    few = f"{first}:{first + small * size - 1}"
    clips_few = os.path.join(work, "few", "clips")
    for a in range(first, first + small * size, size):
        _run([usdskin, "track-chunk", copy, "--chunk", f"{a}:{a + size - 1}", "--clip-dir", clips_few,
              "--lead-in", str(lead_in), "--frames", few, "--quiet"])
    out_few = os.path.join(work, "few", "shot.skin.usda")
    _, _, rss_few = assemble(copy, clips_few, out_few, few)
    opener = ("import sys, time; from pxr import Usd; t = time.perf_counter(); "
              "s = Usd.Stage.Open(sys.argv[1]); "
              "p = s.GetPrimAtPath('/World/Finger/Skin_tracked').GetAttribute('points'); "
              "p.Get(float(sys.argv[2])); p.Get(float(sys.argv[3])); print(time.perf_counter() - t)")

    def open_time(path: str) -> float:
        r = subprocess.run([sys.executable, "-c", opener, path, str(first), str(last)], capture_output=True,
                           text=True, check=True)
        return float(r.stdout.strip())

    open_farm, open_single = open_time(out), open_time(single)
    # the output over the job's crate copy instead of the text shot: what the assembled layer and
    # its clips cost to open, apart from the shot's parse
    from pxr import Sdf

    probe = os.path.join(os.path.dirname(out), "over-copy.usda")
    layer = Sdf.Layer.CreateNew(probe)
    layer.TransferContent(Sdf.Layer.FindOrOpen(out))
    layer.subLayerPaths[0] = os.path.relpath(copy, os.path.dirname(out))
    layer.Save()
    open_copy = open_time(probe)
    crit = max(w for w, _ in task_times) + wall_a
    crit_cpu = max(c for _, c in task_times) + cpu_a
    return [
        ("4", f"usdskin farm: 1 shot of {n} frames in {len(task_times)} chunks, wall s (CPU s)",
         f"{wall_f:.1f} ({cpu_f:.1f})", "", "< 5 s", "met" if wall_f < 5 else "missed"),
        ("4", f"usdskin farm: {shots} such shots ({shots * len(task_times)} Track tasks), wall s (CPU s)",
         f"{wall_m:.1f} ({cpu_m:.1f})", "", "< 5 s", "met" if wall_m < 5 else "missed"),
        ("4", f"assemble of {len(task_times)} chunks, wall s (CPU s)", f"{wall_a:.1f} ({cpu_a:.1f})", "",
         "< 10 s", "met" if wall_a < 10 else "missed"),
        ("4", f"assemble peak RSS MiB: {len(task_times)} chunks / {small} chunks",
         f"{rss_a:.0f} / {rss_few:.0f}", "", "flat", f"ratio {rss_a / rss_few:.2f}"),
        ("4", "open the output layer and read points at the first and last frame, s",
         f"{open_farm:.2f}", f"{open_single:.2f}", "< 1 s", "met" if open_farm < 1 else "missed"),
        ("4", "the same with the output's sublayer pointed at the job's crate copy, s", f"{open_copy:.2f}",
         "", "< 1 s", "met" if open_copy < 1 else "missed"),
        ("4", "tasks one after another: slowest task + assemble, wall s (CPU s); single process",
         f"{crit:.1f} ({crit_cpu:.1f})", f"{wall_s:.1f} ({cpu_s:.1f})", "", f"{crit / wall_s:.2f}x wall"),
    ]


def cmd_large(args: argparse.Namespace) -> None:
    work = tempfile.mkdtemp(prefix="usdskin-large-", dir=args.work)
    _print_table(large(args.shot, args.chunks, args.shots, args.small, args.lead_in, work))
    print(f"outputs kept in {work}")


def cold_rows(work: str) -> list[Row]:
    """Item 1: the bundled example with an empty numba cache (a fresh install), after the
    job's ``usdskin warm``, and warm."""
    usdskin = _tool("usdskin")
    example = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "studio_examples",
                           "finger", "shot", "shot.usda")
    track = [usdskin, "track", example, "-o", os.path.join(work, "cold.usda"), "-q"]
    out = {}
    for label, cache, steps in (("empty", "a", [track]), ("warmed", "b", [[usdskin, "warm"], track]),
                                ("warm", "b", [track]), ("stamp", "b", [[usdskin, "warm"]])):
        env = {**os.environ, "NUMBA_CACHE_DIR": os.path.join(work, "numba-" + cache)}
        out[label] = [_run(argv, env=env)[:2] for argv in steps]
    (we, ce), = out["empty"]
    (ww, cw), = out["warm"]
    (wwarm, cwarm), (wt, ct) = out["warmed"]
    (wst, cst), = out["stamp"]
    return [
        ("1", "bundled example, first run on a fresh install (empty kernel cache), wall s (CPU s)",
         f"{we:.1f} ({ce:.1f})", f"{ww:.1f} ({cw:.1f})", "<= warm + 5 s",
         "met" if we <= ww + 5 else f"missed (+{we - ww:.1f} s)"),
        ("1", "the same after the job's usdskin warm: warm s (CPU s), then the track",
         f"{wwarm:.1f} ({cwarm:.1f}), {wt:.1f} ({ct:.1f})", f"{ww:.1f} ({cw:.1f})", "<= warm + 5 s",
         "met" if wt <= ww + 5 else f"missed (+{wt - ww:.1f} s)"),
        ("1", "usdskin warm on a filled cache (its stamp), wall s (CPU s)", f"{wst:.1f} ({cst:.1f})",
         "", "", ""),
    ]


def lead_in_rows(shot_dir: str, chunks: int, lead_ins: list[int], work: str) -> list[Row]:
    """Item 2: chunked runs (tasks one after another, no openjd) at each lead-in, per-frame
    2D RMSE against the single process's; and a task's set-up costs, text shot against copy."""
    shot, truth = os.path.join(shot_dir, "shot", "shot.usda"), os.path.join(shot_dir, "truth")
    usdskin = _tool("usdskin")
    first, last = _frame_range(shot)
    size = -(-(last - first + 1) // chunks)
    single = os.path.join(work, "single.usda")
    _run([usdskin, "track", shot, "-o", single, "-q"])
    ref = _rmse(single, truth, os.path.join(work, "single.json"))
    job = os.path.join(work, "job")
    _run([usdskin, "farm", shot, "-o", job, "--chunk", str(size)])
    copy = _template_tasks(os.path.join(job, "template.yaml"), "Track")[0]["Shot"]
    rows: list[Row] = []
    second = f"{first + size}:{first + 2 * size - 1}"
    for label, path in (("text shot", shot), ("crate copy", copy)):
        c = task_costs(path, second, 8, work)
        rows.append(("2", f"a Track task's CPU s ({second}, lead-in 8), opening the {label}: import, open, "
                          "set-up (cameras, body, texture, refinement), frames, all",
                     ", ".join(f"{c[k]:.2f}" for k in STAGE_KEYS),
                     "", "", ""))
    for k in lead_ins:
        clips = os.path.join(work, f"clips{k}")
        cpu = 0.0
        for a in range(first, last + 1, size):
            cpu += _run([usdskin, "track-chunk", copy, "--chunk", f"{a}:{min(a + size - 1, last)}",
                         "--clip-dir", clips, "--lead-in", str(k), "-q"])[1]
        out = os.path.join(work, f"farm{k}.usda")
        _run([usdskin, "assemble", copy, "--clip-dir", clips, "-o", out, "--lead-in", str(k)])
        got = _rmse(out, truth, os.path.join(work, f"farm{k}.json"))
        diffs = [(y - x, f) for (f, x), (_, y) in zip(ref, got, strict=True)]
        worse, at = max(diffs)
        better, bat = min(diffs)
        worst = max(abs(worse), abs(better))
        rows.append(("2", f"lead-in {k}, {chunks} chunks: per-frame 2D RMSE farm minus single, worst worse "
                          f"(frame), worst better (frame); the chunks' CPU s",
                     f"{worse:+.3f} ({at}), {better:+.3f} ({bat}); {cpu:.1f}", "0",
                     "|diff| <= 0.05 px", "met" if worst <= 0.05 else "missed"))
    return rows


def cmd_table(args: argparse.Namespace) -> None:
    work = tempfile.mkdtemp(prefix="usdskin-farm-table-", dir=args.work)
    rows: list[Row] = []
    for sub_dir in ("cold", "lead-in", "critical", "large"):
        os.makedirs(os.path.join(work, sub_dir))
    # each part's rows are printed when it ends, before the next part starts
    for name, fn in (("lead-in", lambda: lead_in_rows(args.critical_shot, args.chunks, args.lead_ins,
                                                      os.path.join(work, "lead-in"))),
                     ("critical", lambda: critical_path(args.critical_shot, args.chunks, args.lead_in,
                                                        args.core, os.path.join(work, "critical"))),
                     ("large", lambda: large(args.large_shot, args.large_chunks, args.shots, args.small,
                                             args.lead_in, os.path.join(work, "large"))),
                     ("cold", lambda: cold_rows(os.path.join(work, "cold")))):
        if name in args.skip:
            continue
        part = fn()
        print(f"-- {name}:", flush=True)
        _print_table(part)
        rows += part
    _print_table(rows)
    print(f"outputs kept in {work}")


def _print_table(rows: list[Row]) -> None:
    print("| item | measure | farm | single process | target | ratio / met |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print("| " + " | ".join(r) + " |")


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
    cp = sub.add_parser("critical-path",
                        help="each Track task alone on one core, then Assemble, vs one process")
    cp.add_argument("--shot", required=True, help="folder with shot/shot.usda and truth/")
    cp.add_argument("--chunks", type=int, default=4)
    cp.add_argument("--lead-in", type=int, default=8)
    cp.add_argument("--core", type=int, default=0, help="the core every process is pinned to (taskset)")
    cp.add_argument("--work", default=None)
    lg = sub.add_parser("large", help="farm, assemble and open of a long shot in many chunks, and many shots")
    lg.add_argument("--shot", required=True, help="folder with shot/shot.usda")
    lg.add_argument("--chunks", type=int, default=40)
    lg.add_argument("--shots", type=int, default=20)
    lg.add_argument("--small", type=int, default=4, help="chunks of the assemble whose peak RSS is compared")
    lg.add_argument("--lead-in", type=int, default=8)
    lg.add_argument("--work", default=None)
    tb = sub.add_parser("table", help="items 1-4 of issue 18 in one table")
    tb.add_argument("--critical-shot", required=True,
                    help="the 240-frame shot folder (critical path, lead-in)")
    tb.add_argument("--large-shot", required=True, help="the 2,000-frame shot folder")
    tb.add_argument("--chunks", type=int, default=4)
    tb.add_argument("--lead-in", type=int, default=8)
    tb.add_argument("--lead-ins", type=int, nargs="+", default=[2, 4, 8])
    tb.add_argument("--core", type=int, default=0)
    tb.add_argument("--large-chunks", type=int, default=40)
    tb.add_argument("--shots", type=int, default=20)
    tb.add_argument("--small", type=int, default=4)
    tb.add_argument("--skip", nargs="*", default=[], choices=["cold", "lead-in", "critical", "large"])
    tb.add_argument("--work", default=None)
    args = ap.parse_args(argv)
    {"job": cmd_job, "memory": cmd_memory, "cold": cmd_cold, "lead-in": cmd_lead_in,
     "critical-path": cmd_critical_path, "large": cmd_large, "table": cmd_table}[args.cmd](args)


if __name__ == "__main__":
    main()
