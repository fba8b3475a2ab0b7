"""``usdskin farm`` refuses, when the job is written, what would make its tasks fail or
track something else: a bad setting, a path the job runner would substitute into
(``{{...}}``) or USD could not record, more tasks than a step holds; and the ``openjd
run`` hint it prints is a command a shell runs as it is."""

from __future__ import annotations

import os
import shlex
import shutil

import pytest
from conftest import Cli, Tracked, run_script
from test_cli import assert_one_line_error

from usdskin.errors import EXIT_OK, EXIT_OUTPUT, EXIT_USAGE, UsageError
from usdskin.farm.job import MAX_TASKS_PER_STEP, FarmShot, build_template, chunks, smallest_chunk


def _shot_in(tracked: Tracked, folder) -> str:
    shutil.copytree(os.path.dirname(tracked.shot.shot), folder)
    return os.path.join(folder, "shot.usda")


def test_an_unknown_flow_backend_fails_when_the_job_is_written(cli: Cli, tracked: Tracked, tmp_path) -> None:
    """Not a job whose every Track task fails on its worker."""
    job = tmp_path / "job"
    runs = cli.both("farm", tracked.shot.shot, "-o", job, "--flow", "bogus")
    assert [r.code for r in runs] == [EXIT_USAGE, EXIT_USAGE], runs
    assert_one_line_error(runs, "unknown flow backend 'bogus'", "dis")
    assert not job.exists()


def test_a_shot_path_holding_braces_is_refused(cli: Cli, tracked: Tracked, tmp_path) -> None:
    """The job runner would substitute ``{{RawParam.Usdskin}}`` in the shot's path and the
    tasks would track another path."""
    shot = _shot_in(tracked, tmp_path / "{{RawParam.Usdskin}}" / "shot")
    job = tmp_path / "job"
    run = cli.inproc("farm", shot, "-o", job)
    assert run.code == EXIT_USAGE, run.err
    assert_one_line_error([run], "{{RawParam.Usdskin}}", "job parameter")
    assert not job.exists()


def test_a_job_folder_holding_braces_is_refused(cli: Cli, tracked: Tracked, tmp_path) -> None:
    parent = tmp_path / "{{Param.JobDir}}"
    parent.mkdir()
    run = cli.inproc("farm", tracked.shot.shot, "-o", parent / "job")
    assert run.code == EXIT_USAGE, run.err
    assert_one_line_error([run], "job folder", "{{Param.JobDir}}")
    assert os.listdir(parent) == []


def test_a_newline_in_the_shot_folder_is_refused_when_the_job_is_written(cli: Cli, tracked: Tracked,
                                                                         tmp_path) -> None:
    """Every Track task would succeed and the Assemble step fail: refused at once."""
    shot = _shot_in(tracked, tmp_path / "day\n2" / "shot")
    run = cli.inproc("farm", shot, "-o", tmp_path / "job")
    assert run.code == EXIT_OUTPUT, run.err
    assert_one_line_error([run], "shot path", "day\\n2", "control character")
    assert not (tmp_path / "job").exists()


def test_more_tasks_than_a_step_holds_are_refused_with_the_chunk_that_fits() -> None:
    shots = [FarmShot("/s/a.usda", "a", 1001, 1800), FarmShot("/s/b.usda", "b", 1, 500)]
    with pytest.raises(UsageError, match=r"1300 Track tasks of 1 frames; .* 1024: give --chunk 2 or more"):
        build_template(shots, 1, [], 8, [])
    least = smallest_chunk([800, 500])
    assert sum(len(chunks(s.first, s.last, least)) for s in shots) <= MAX_TASKS_PER_STEP
    assert sum(len(chunks(s.first, s.last, least - 1)) for s in shots) > MAX_TASKS_PER_STEP
    build_template(shots, least, [], 8, [])


def test_the_printed_openjd_hint_is_shell_quoted(cli: Cli, tracked: Tracked, tmp_path) -> None:
    job = tmp_path / "it's a job; $(touch x)"
    run = cli.inproc("farm", tracked.shot.shot, "-o", job, "--chunk", "3")
    assert run.code == EXIT_OK, run.err
    command = run.out.split("`")[1]
    argv = shlex.split(command)
    assert argv[:2] == ["openjd", "run"] and argv[2] == str(job / "template.yaml"), argv
    assert os.path.isfile(argv[2])


def test_warm_refuses_no_jobs_in_one_line() -> None:
    r = run_script("warm", "--jobs", 0)
    assert r.code == 2 and len(r.err.strip().splitlines()) == 1 and "--jobs" in r.err, r.err
