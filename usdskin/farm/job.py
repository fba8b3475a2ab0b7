"""``usdskin farm``: an Open Job Description job that tracks shots on a render farm.

The job bundle (``JOBDIR/template.yaml`` and ``JOBDIR/parameter_values.yaml``, the layout
``deadline bundle submit`` takes) has two steps, and every command in it is a ``usdskin``
subcommand, so a worker needs nothing but the installed package:

``Usdskin`` (a job environment)
    sets numba's cache folder to the ``KernelCache`` job parameter (a folder on shared
    storage: the cache is the farm's, compiled by the first worker of the first job and only
    loaded by every later one; empty: numba's own). The install itself is the studio's: a
    queue environment entered before it activates a venv, rez or conda environment.
``Kernels`` (the Track step's environment)
    entered once per worker session before its first Track task: ``usdskin warm`` compiles
    the tracker's numba kernels into the cache on all the worker's cores
    (:mod:`usdskin.runs.kernel_cache`), so a fresh worker's first task does not compile them one
    by one.
``Vectors`` (only with ``--set prediction=flow``)
    one task per chunk: ``usdskin vectors SHOT --chunk A:B -o JOBDIR/WORK/vectors``, the
    predictive flow as EXR motion vectors that the Track tasks read.
``Track``
    one task per chunk of frames of each shot (task parameters ``Shot``, ``Work`` and
    ``Frames`` zipped together): ``usdskin track-chunk SHOT --chunk A:B --clip-dir
    JOBDIR/WORK/clips``. Tasks are independent: run them on as many workers as there are.
    ``SHOT`` is the job's crate copy of the shot, ``JOBDIR/WORK/WORK.shot.usdc``
    (:mod:`usdskin.usd.shot_copy`), written by ``usdskin farm``: no task parses a long text shot.
``Assemble``
    depends on ``Track``; one task per shot: ``usdskin assemble SHOT --clip-dir ... -o
    JOBDIR/WORK/WORK.skin.usda``.

The tracking settings given to ``usdskin farm`` are resolved (the preset applied) and written
into every command as ``--set NAME=VALUE`` (:func:`usdskin.config.to_assignments`), so the
chunks and the assemble step track exactly as ``usdskin track`` would (the assemble step checks
each clip's fingerprint).
The template is validated with ``openjd-model`` before anything is written; the bundle is
written into a temporary folder and renamed into place.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from usdskin.errors import OutputError, UsageError

TEMPLATE = "template.yaml"
#: Open Job Description's limits (``jobtemplate-2023-09``): tasks in one step's parameter
#: range, and characters in one parameter value.
MAX_TASKS_PER_STEP = 1024
MAX_VALUE_CHARS = 1024
PARAMETER_VALUES = "parameter_values.yaml"
#: Default frames per Track task. Every chunk but the first also tracks ``lead-in + 1``
#: frames and starts a process (about 10 s CPU on the benchmark shot): with the default
#: lead-in of 8, 50-frame chunks spend about 1.2x the single-process CPU (docs/farm.md).
DEFAULT_CHUNK = 50


@dataclass(frozen=True)
class FarmShot:
    """One shot in the job: its layer, its work folder's name and its frame range."""

    path: str
    work: str
    first: int
    last: int


def check_shot(shot: str, *, prims: list[str] | None = None,
               overrides: dict[str, object] | None = None, copy_to: str | None = None) -> tuple[int, int]:
    """Check ``shot`` as its Track tasks would before their first frame, so a job is never
    written whose every task fails; returns the first and last frame its requests track.

    Every request is read with the settings (:func:`~usdskin.runs.run_record.read_requests`),
    its flow backend made, its landmarks model loaded, and the shot's path checked as a
    USD asset path (:func:`~usdskin.usd.layer_writer.check_asset_path`: the Assemble step's
    output layer sublayers it) and as a job parameter value (:func:`check_job_value`).
    ``copy_to``: then write the shot's crate copy there (:mod:`usdskin.usd.shot_copy`), from
    the stage this check opened, so the shot is parsed once for both."""
    from usdskin.runs.run_record import flow_backend, read_requests
    from usdskin.usd.layer_writer import check_asset_path

    path = os.path.abspath(shot)
    check_job_value(path, "shot")
    reader, requests = read_requests(shot, prims, overrides)
    check_asset_path(path, "shot")
    for req in requests:
        flow_backend(req.config)
        if req.config.landmarks_model is not None:
            from usdskin.landmarks.model import LandmarkModel

            LandmarkModel.load(req.config.landmarks_model)
    if copy_to is not None:
        from usdskin.usd.shot_copy import write_shot_copy

        check_job_value(copy_to, "shot copy")
        os.makedirs(os.path.dirname(copy_to), exist_ok=True)
        write_shot_copy(reader.stage, reader.source, sorted(reader.layer_hashes()), copy_to)
    return min(r.frames[0] for r in requests), max(r.frames[-1] for r in requests)


def copy_path(job_dir: str, work: str) -> str:
    """Where ``usdskin farm`` writes the crate copy of shot ``work`` that its tasks open:
    ``JOBDIR/WORK/WORK.shot.usdc``."""
    return os.path.join(os.path.abspath(job_dir), work, f"{work}.shot.usdc")


def check_job_value(value: str, what: str) -> None:
    """Refuse text the job runner would not pass through as it is: ``{{`` or ``}}`` (Open
    Job Description reads ``{{...}}`` as a parameter to substitute, and has no escape), or
    more than :data:`MAX_VALUE_CHARS` characters."""
    if "{{" in value or "}}" in value:
        raise UsageError(f"{what} {value!r} holds '{{{{' or '}}}}', which the job runner would read as a job "
                         "parameter (Open Job Description has no escape for them): rename it")
    if len(value) > MAX_VALUE_CHARS:
        raise UsageError(f"{what} {value[:60]!r}... is {len(value)} characters; a job parameter holds at "
                         f"most {MAX_VALUE_CHARS}")


def smallest_chunk(lengths: list[int]) -> int:
    """The fewest frames per Track task that keeps shots of ``lengths`` frames within
    :data:`MAX_TASKS_PER_STEP` tasks."""
    size = max(1, -(-sum(lengths) // MAX_TASKS_PER_STEP))
    while sum(-(-n // size) for n in lengths) > MAX_TASKS_PER_STEP:
        size += 1
    return size


def chunks(first: int, last: int, size: int) -> list[tuple[int, int]]:
    """``first..last`` cut into runs of ``size`` frames (the last one may be shorter)."""
    return [(a, min(a + size - 1, last)) for a in range(first, last + 1, size)]


def work_names(paths: list[str]) -> list[str]:
    """A distinct folder name per shot: its file stem, numbered when two shots share one."""
    stems = [re.sub(r"[^A-Za-z0-9_.-]", "_", os.path.splitext(os.path.basename(p))[0]) for p in paths]
    return [f"{i:02d}_{s}" if stems.count(s) > 1 else s for i, s in enumerate(stems)]


#: The Track step's environment: once per worker session, before its first Track task,
#: ``usdskin warm`` compiles the tracker's kernels into numba's cache on every core, so that no
#: task compiles them one after another (a cache it already filled costs ~0.2 s: its stamp).
#: The Assemble step compiles nothing and does without it.
WARM_ENVIRONMENT = {
    "name": "Kernels",
    "description": "Once per worker session, before its first Track task: compile the tracker's kernels into "
                   "numba's cache on every core (usdskin warm), or find them there already.",
    "script": {"actions": {"onEnter": {"command": "{{Param.Usdskin}}", "args": ["warm"]}}},
}


def build_template(shots: list[FarmShot], chunk: int, settings: list[str], lead_in: int,
                   assemble_only: list[str], vectors: bool = False) -> dict:
    """The job template (an Open Job Description ``jobtemplate-2023-09`` document).

    ``settings`` are the ``usdskin`` tracking arguments (``--set NAME=VALUE``, ``--prim``)
    given to every step; ``assemble_only``
    flags only to the assemble step (e.g. ``--no-sublayer``). ``vectors`` (for the flow
    predictor) adds a ``Vectors`` step before ``Track`` that fills each shot's
    motion-vector cache chunk by chunk.
    """
    for arg in (*settings, *assemble_only):
        check_job_value(arg, "setting")
    shot_col, work_col, frames_col = [], [], []
    for s in shots:
        check_job_value(s.path, "shot")
        for a, b in chunks(s.first, s.last, chunk):
            shot_col.append(s.path)
            work_col.append(s.work)
            frames_col.append(f"{a}:{b}")
    if len(frames_col) > MAX_TASKS_PER_STEP:
        least = smallest_chunk([s.last - s.first + 1 for s in shots])
        raise UsageError(f"the job would have {len(frames_col)} Track tasks of {chunk} frames; a step holds "
                         f"at most {MAX_TASKS_PER_STEP}: give --chunk {least} or more")
    clip_dir = "{{Param.JobDir}}/{{Task.Param.Work}}/clips"
    track_args = ["track-chunk", "{{Task.Param.Shot}}", "--chunk", "{{Task.Param.Frames}}",
                  "--clip-dir", clip_dir, "--lead-in", str(lead_in), "--quiet", *settings]
    assemble_args = ["assemble", "{{Task.Param.Shot}}", "--clip-dir", clip_dir,
                     "-o", "{{Param.JobDir}}/{{Task.Param.Work}}/{{Task.Param.Work}}.skin.usda",
                     "--lead-in", str(lead_in), *settings, *assemble_only]
    vectors_dir = "{{Param.JobDir}}/{{Task.Param.Work}}/vectors"
    if vectors:
        track_args[6:6] = ["--vectors", vectors_dir]
    chunk_space = {
        "taskParameterDefinitions": [
            {"name": "Shot", "type": "PATH", "range": shot_col},
            {"name": "Work", "type": "STRING", "range": work_col},
            {"name": "Frames", "type": "STRING", "range": frames_col},
        ],
        "combination": "(Shot, Work, Frames)",
    }
    names = ", ".join(s.work for s in shots)
    template = {
        "specificationVersion": "jobtemplate-2023-09",
        "name": f"usdskin: {names}"[:128],
        "description": "Skin tracking by usdskin: chunks of frames in parallel, then one assemble per shot.",
        "parameterDefinitions": [
            {"name": "JobDir", "type": "PATH", "objectType": "DIRECTORY", "dataFlow": "INOUT",
             "default": ".", "description": "Folder of the clips and outputs (default: the bundle's)."},
            {"name": "Usdskin", "type": "STRING", "default": "usdskin",
             "description": "The usdskin command on the workers."},
            {"name": "KernelCache", "type": "STRING", "default": "",
             "description": "A folder every worker can write, where the compiled kernels are kept "
                            "(NUMBA_CACHE_DIR) so that only the first worker of a farm compiles them; "
                            "empty: numba's own (beside the installed sources, or the user's cache)."},
        ],
        "jobEnvironments": [{
            "name": "Usdskin",
            "description": "Every session: where the compiled kernels are kept. The install itself (a "
                           "venv, rez or conda activation) is the studio's, entered before it (a queue "
                           "environment).",
            "variables": {"NUMBA_CACHE_DIR": "{{Param.KernelCache}}"},
        }],
        "steps": [
            {
                "name": "Track",
                "description": "Track one chunk of frames of one shot into a value clip.",
                "parameterSpace": chunk_space,
                "stepEnvironments": [WARM_ENVIRONMENT],
                "script": {"actions": {"onRun": {"command": "{{Param.Usdskin}}", "args": track_args}}},
            },
            {
                "name": "Assemble",
                "description": "Stitch a shot's chunk clips into its skin layer.",
                "dependencies": [{"dependsOn": "Track"}],
                "parameterSpace": {
                    "taskParameterDefinitions": [
                        {"name": "Shot", "type": "PATH", "range": [s.path for s in shots]},
                        {"name": "Work", "type": "STRING", "range": [s.work for s in shots]},
                    ],
                    "combination": "(Shot, Work)",
                },
                "script": {"actions": {"onRun": {"command": "{{Param.Usdskin}}", "args": assemble_args}}},
            },
        ],
    }
    if vectors:
        vectors_args = ["vectors", "{{Task.Param.Shot}}", "-o", vectors_dir,
                        "--chunk", "{{Task.Param.Frames}}", *settings]
        template["steps"].insert(0, {
            "name": "Vectors",
            "description": "Plate-to-plate flow of one chunk as EXR motion vectors (w_p, cached).",
            "parameterSpace": chunk_space,
            "script": {"actions": {"onRun": {"command": "{{Param.Usdskin}}", "args": vectors_args}}},
        })
        template["steps"][1]["dependencies"] = [{"dependsOn": "Vectors"}]
    return template


def validate(template: dict, job_dir: str) -> int:
    """Check the template with ``openjd-model`` as a farm would; returns the task count.

    Raises :class:`UsageError` naming what the model rejects.
    """
    from openjd.model import (
        DecodeValidationError,
        StepParameterSpaceIterator,
        create_job,
        decode_job_template,
        preprocess_job_parameters,
    )

    try:
        jt = decode_job_template(template=template)
        values = preprocess_job_parameters(job_template=jt, job_parameter_values={},
                                           job_template_dir=Path(job_dir), current_working_dir=Path(job_dir))
        job = create_job(job_template=jt, job_parameter_values=values)
    except (DecodeValidationError, ValueError) as exc:
        raise UsageError(f"the job template does not validate: {' '.join(str(exc).split())}") from None
    return sum(len(StepParameterSpaceIterator(space=s.parameterSpace)) for s in job.steps)


def check_job_folder(job_dir: str) -> str:
    """Refuse a job folder that cannot be written or recorded; returns its absolute path."""
    from usdskin.usd.layer_writer import check_asset_path

    job_dir = os.path.abspath(job_dir)
    parent = os.path.dirname(job_dir)
    if not os.path.isdir(parent):
        raise OutputError(f"job folder's parent does not exist: {parent}")
    if os.path.exists(job_dir) and not os.path.isdir(job_dir):
        raise OutputError(f"job folder {job_dir} is a file")
    check_job_value(job_dir, "job folder")
    check_asset_path(job_dir, "job folder")  # the clips and outputs the Assemble step records
    return job_dir


def write_bundle(job_dir: str, template: dict) -> int:
    """Validate ``template`` and write the bundle into ``job_dir`` (created; an existing
    bundle there is replaced, its clips kept for reuse); returns the number of tasks."""
    import yaml

    job_dir = check_job_folder(job_dir)
    tasks = validate(template, job_dir)
    os.makedirs(job_dir, exist_ok=True)
    values = {"parameterValues": [{"name": "JobDir", "value": job_dir}]}
    staging = tempfile.mkdtemp(prefix=".bundle-", dir=job_dir)
    try:
        for name, doc in ((TEMPLATE, template), (PARAMETER_VALUES, values)):
            with open(os.path.join(staging, name), "w", encoding="utf-8") as fh:
                yaml.safe_dump(doc, fh, sort_keys=False, width=1000)
        for name in (PARAMETER_VALUES, TEMPLATE):  # the template last: its presence means done
            os.replace(os.path.join(staging, name), os.path.join(job_dir, name))
    except OSError as exc:
        raise OutputError(f"cannot write the job bundle in {job_dir}: {exc.strerror or exc}") from None
    finally:
        with contextlib.suppress(OSError):
            shutil.rmtree(staging)
    return tasks
