"""``usdskin warm``: compile the tracker's numba kernels into numba's cache, in parallel.

Every kernel is ``cache=True`` and compiles on its first call, one after another: a run on a
fresh install or a fresh farm worker spends about 14 s of CPU compiling (bundled example,
README) before its first frames are tracked at full speed. This module compiles the kernels
that a default ``usdskin track`` calls, with the argument types it calls them with
(:data:`KERNELS`), spread over the machine's cores in separate processes; each compiled kernel
is written to numba's cache (``NUMBA_CACHE_DIR`` when set, else beside the installed sources
or in the user's cache folder), where the next run loads it in milliseconds (all 25: 0.33 s
CPU, most of it LLVM's start). A kernel already in the cache is only loaded. A farm job runs
it once per worker session, in its environment's enter action (:mod:`usdskin.farm.job`). Kernels
a run uses beyond the list (another predictor, a refinement pass) compile on their first call.

Loading all of them still costs a process its imports of the tracker and numba (1.5-2 s CPU),
which a farm session would pay before each task it runs alone. So a warm that filled the cache
leaves a stamp in it (:data:`STAMP`): numba's version, this install's version, the CPU's name
and features and each kernel module's source size and time stamp, the keys numba caches a
kernel by. A later warm whose stamp matches does nothing (about 0.1 s: no numba, no tracker
imported). A stamp that matches a cache someone emptied costs only speed: the kernels then
compile on their first call, as without ``usdskin warm``.

``tests/test_farm.py`` checks the list: after ``usdskin warm`` into an empty cache, tracking
the bundled example writes nothing more to it (regenerate the list with :func:`used_kernels`
after a kernel's arguments change).
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

#: Argument type codes of :data:`KERNELS`: ``f8[2]`` a C-contiguous 2-D float64 array,
#: ``f8[2r]`` the same read-only, ``f8`` a scalar.
_DTYPES = {"f8": "float64", "f4": "float32", "i8": "int64", "i4": "int32", "i1": "int8",
           "u4": "uint32", "b1": "boolean"}

#: (module in ``usdskin``, kernel, argument types) of every kernel a default run calls, the
#: costliest to compile first (so that parallel processes finish together).
KERNELS: tuple[tuple[str, str, str], ...] = (
    ("geometry.body_view", "_occlusion", "f8[1] f8[2] f8[2] i4[2] i8 i8 i8 i8 f8[2r] i8[2r] i8[2] f8 i1[1]"),
    ("geometry.raster", "_extent", "f8[2] f8[1] i8[2r] b1[1] i8 i8 i8[1]"),
    ("geometry.raster", "_extent", "f8[2] f8[1] i8[2] b1[1] i8 i8 i8[1]"),
    ("geometry.raster", "_scan", "f8[2] f8[1] i8[2r] b1[1] i4[2] f4[3] f8[2] i8 i8 b1"),
    ("geometry.raster", "_scan", "f8[2] f8[1] i8[2] b1[1] i4[2] f4[3] f8[2] i8 i8 b1"),
    ("tracking.reconstruct", "_gauss_newton", "f8[2] f8 f8 f8 f8 f8[2] f8[2] f8 f8 i8 f8 f8[2]"),
    ("tracking.tracker", "_tangent_jacobian", "f8[2] f8 f8 f8[2] f8[2] f8[1] f8[3]"),
    ("geometry.body_view", "_first_hits",
     "f8[1] f8[2] f8[2] i4[2] i8 i8 i8 i8 f8[2r] i8[2r] i8[2] i1[1] i8[1] f8[2] f8[1]"),
    ("media.image_io", "_encode_all", "f4[1] b1 f4[1]"),
    ("registration.control_grid", "_chord",
     "i8[1] f8[2] i8[2] f8[2] f8[3] f8[2] f4[2] f8[1] f8[2] f8[1] f8[2]"),
    ("geometry.body_surface", "_walk_near",
     "f8[2] f8[2] i8[1] f8[2r] i8[2r] i8[2] f8 i8 i8[1] f8[2] f8[1] b1[1]"),
    ("media.image_io", "_half_grey", "u4[3] f4[1] f4[1] f4[2]"),
    ("geometry.raster", "_mix_vertices", "i8[1] f8[2] i8[2r] f8[2r] f8[2]"),
    ("geometry.raster", "_mix_vertices", "i8[1] f8[2] i8[2] f8[2] f8[2]"),
    ("registration.control_grid", "_locate", "f8[2] f8[1] f8 i8[1] i8[1] i8[1] f8[2]"),
    ("tracking.tracker", "_facing", "f8[1] f8[2] f8[2r] i8[1] f8 b1[1]"),
    ("tracking.tracker", "_keep_lifted", "i8[1] i8[1] f8[2] f8[2] i8[1] f8[2] f8[2] f8[2] i8[1] f8[2] b1[1]"),
    ("media.image_io", "_display_grey", "f4[3] b1 f4[1] f4[2]"),
    ("geometry.raster", "_mix_at", "i8[1] i4[1] f4[2] f8[3] f8[2]"),
    ("geometry.raster", "_facing_triangles", "f8[2] i8[2] b1[1] b1[1]"),
    ("geometry.raster", "_mix", "i8[1] f8[2] f8[3] f8[2]"),
    ("registration.control_grid", "_accumulate", "i8[1] f8[2] f8[2] f8[1] f8[3] f8[2]"),
    ("geometry.body_surface", "_unit_normals", "f8[2r] i8[2r] f8[2]"),
    ("registration.mesh_registration", "_add_slide", "f8[2] f8[3] f8[2] b1[1]"),
    ("tracking.tracker", "_same_distance", "f8[1] f8[2] f8[2] f8 f8[1] b1[1]"),
)


def _numba_type(code: str):
    """The numba type of one :data:`KERNELS` argument code."""
    from numba.core import types

    name, _, dims = code.partition("[")
    dtype = getattr(types, _DTYPES[name])
    if not dims:
        return dtype
    dims = dims.rstrip("]")
    return types.Array(dtype, int(dims.rstrip("r")), "C", readonly=dims.endswith("r"))


def compile_kernel(module: str, name: str, args: str) -> float:
    """Compile (or load from the cache) one kernel for its argument types; returns CPU seconds."""
    start = time.process_time()
    dispatcher = getattr(importlib.import_module(f"usdskin.{module}"), name)
    dispatcher.compile(tuple(_numba_type(code) for code in args.split()))
    return time.process_time() - start


def default_jobs() -> int:
    """The cores this process may run on (``taskset`` and container limits respected)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def warm(jobs: int | None = None) -> tuple[int, float]:
    """Compile every kernel of :data:`KERNELS` into numba's cache with ``jobs`` processes
    (default: one per core, at most one per kernel); returns the kernel count and the CPU
    seconds spent, or ``(0, 0.0)`` when the cache's stamp says it holds them all already
    (:func:`cache_is_warm`). With one job the kernels compile in this process."""
    if cache_is_warm():
        return 0, 0.0
    jobs = max(1, min(jobs or default_jobs(), len(KERNELS)))
    if jobs == 1:
        cpu = sum(compile_kernel(*k) for k in KERNELS)
    else:
        # spawn, not fork: a forked child would share this process's LLVM state.
        with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as pool:
            cpu = sum(pool.map(compile_kernel, *zip(*KERNELS, strict=True)))
    _write_stamp()
    return len(KERNELS), cpu


#: The stamp's file name, in numba's cache folder (see :func:`stamp_path`).
STAMP = "usdskin-warm.json"


def stamp_path() -> str:
    """Where the stamp goes: ``NUMBA_CACHE_DIR`` when set, else the ``__pycache__`` beside
    the kernels' sources, where numba's own cache goes."""
    folder = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(os.path.dirname(__file__), "__pycache__")
    return os.path.join(folder, STAMP)


def _stamp() -> dict[str, object]:
    """What the cache's kernels were compiled for: numba caches a kernel by its source
    file's path, size and time stamp and by the CPU; a new install changes the version."""
    from importlib.metadata import version

    import llvmlite.binding as llvm

    from usdskin._version import __version__

    sources = {}
    for module in sorted({m for m, _, _ in KERNELS}):
        spec = importlib.util.find_spec(f"usdskin.{module}")
        origin = spec.origin if spec is not None and spec.origin else ""
        st = os.stat(origin)
        sources[origin] = [st.st_size, st.st_mtime_ns]
    return {"usdskin": __version__, "numba": version("numba"), "python": sys.version,
            "cpu": llvm.get_host_cpu_name(), "features": llvm.get_host_cpu_features().flatten(),
            "kernels": [list(k) for k in KERNELS], "sources": sources}


def cache_is_warm() -> bool:
    """Whether the stamp in numba's cache matches this install and CPU (:func:`_stamp`)."""
    try:
        with open(stamp_path(), encoding="utf-8") as fh:
            return json.load(fh) == json.loads(json.dumps(_stamp()))
    except (OSError, ValueError):
        return False


def _write_stamp() -> None:
    """Leave the stamp after a warm; a cache folder that cannot be written gets none (the
    next warm then loads the kernels again)."""
    path = stamp_path()
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(_stamp(), fh)
        os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            os.remove(tmp)


def used_kernels() -> list[tuple[str, str, str]]:
    """The kernels of the ``usdskin`` modules loaded in this process that have been compiled,
    with their argument types in :data:`KERNELS`'s codes: run a default track in-process,
    then print these to regenerate the list."""
    import sys

    from numba.core import types
    from numba.core.registry import CPUDispatcher

    codes = {getattr(types, v): k for k, v in _DTYPES.items()}
    found = []
    for module in sorted(m for m in sys.modules if m.startswith("usdskin.")):
        for name, obj in sorted(vars(sys.modules[module]).items()):
            if isinstance(obj, CPUDispatcher) and obj.py_func.__module__ == module:
                for sig in obj.signatures:
                    parts = [f"{codes[t.dtype]}[{t.ndim}{'' if t.mutable else 'r'}]"
                             if isinstance(t, types.Array) else codes[t] for t in sig]
                    found.append((module.removeprefix("usdskin."), name, " ".join(parts)))
    return found
