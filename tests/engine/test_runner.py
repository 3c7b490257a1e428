"""The job runner through the real CLI: skip, resume, cancel, locking, output modes."""

import json
import signal
import time

import pytest
from conftest import INGEST, read_until, run_engine, start_engine

from engine.core import portable, protocol


def _stage_states(run) -> list[tuple[str, str]]:
    return [(m.name, m.state) for m in run.of_type(protocol.Stage)]


def test_rerun_skips_a_finished_stage_and_redoes_it_when_inputs_change(tmp_path, photo_factory):
    folder = tmp_path / "photos"
    photo_factory(folder, 4)
    job = tmp_path / "job"
    first = run_engine(*INGEST, "--job", str(job), "--photos", str(folder))
    assert first.returncode == 0 and _stage_states(first) == [("ingest", "started"), ("ingest", "finished")]
    assert isinstance(first.messages[0], protocol.Hello) and first.messages[0].device == "cpu"
    assert isinstance(first.messages[-1], protocol.Result)
    assert first.messages[-1].path == str(job.resolve() / "ingest" / "ingest.json")
    stamp = (job / "ingest" / "record.json").stat().st_mtime_ns

    again = run_engine(*INGEST, "--job", str(job))  # photo sets come from job.json
    assert again.returncode == 0 and _stage_states(again) == [("ingest", "skipped")]
    assert not again.of_type(protocol.Progress)
    assert (job / "ingest" / "record.json").stat().st_mtime_ns == stamp

    photo_factory(folder, 1, prefix="extra", offset=9)
    changed = run_engine(*INGEST, "--job", str(job))
    assert _stage_states(changed) == [("ingest", "started"), ("ingest", "finished")]
    assert len(json.loads((job / "ingest" / "ingest.json").read_text())["sets"][0]["photos"]) == 5

    option = run_engine(*INGEST, "--job", str(job), "--ingest.max-side", "320")
    assert _stage_states(option) == [("ingest", "started"), ("ingest", "finished")]
    spec = json.loads((job / "job.json").read_text())
    assert spec["spec"]["overrides"] == {"ingest": {"max_side": 320}}
    assert spec["config"]["ingest"]["max_side"] == 320
    photo = json.loads((job / "ingest" / "ingest.json").read_text())["sets"][0]["photos"][0]
    assert max(photo["width"], photo["height"]) == 320

    # Every message of every run is in the job's event log, in order.
    events = [protocol.decode(line) for line in (job / "events.jsonl").read_text().splitlines()]
    assert events == first.messages + again.messages + changed.messages + option.messages


def test_a_single_stage_runs_alone_and_force_redoes_it(tmp_path, photo_factory):
    folder = tmp_path / "photos"
    photo_factory(folder, 3)
    job = tmp_path / "job"
    assert run_engine(*INGEST, "--job", str(job), "--photos", str(folder)).returncode == 0
    assert _stage_states(run_engine("ingest", "--job", str(job))) == [("ingest", "skipped")]
    forced = run_engine("ingest", "--job", str(job), "--force")
    assert _stage_states(forced) == [("ingest", "started"), ("ingest", "finished")]
    missing = run_engine("ingest", "--job", str(tmp_path / "nope"))
    assert missing.returncode == protocol.EXIT_FAILED and missing.error.code == "JOB_INVALID"
    assert missing.error.message == f"{tmp_path / 'nope' / 'job.json'} does not exist"


@pytest.mark.parametrize("how", ["sigterm", "stdin"])
def test_cancel_stops_within_two_seconds_and_resumes(tmp_path, slow_set, how):
    job = tmp_path / "job"
    process = start_engine(*INGEST, "--job", str(job), "--photos", str(slow_set), "--preset", "high")
    read_until(process, lambda m: isinstance(m, protocol.Progress) and m.done >= 3)
    asked = time.monotonic()
    if how == "sigterm":
        process.send_signal(signal.SIGTERM)
    else:
        process.stdin.write("cancel\n")
        process.stdin.flush()
    rest = [protocol.decode(line) for line in process.stdout]
    process.wait(timeout=10)
    latency = time.monotonic() - asked
    assert process.returncode == protocol.EXIT_CANCELLED
    assert latency < 2.0, f"cancel took {latency:.2f} s"
    assert rest[-1] == protocol.Cancelled("ingest")
    assert not (job / "ingest").exists() and (job / ".ingest.partial" / "photos.jsonl").exists()
    saved = len((job / ".ingest.partial" / "photos.jsonl").read_text().splitlines())
    assert 3 <= saved < 40

    resumed = run_engine(*INGEST, "--job", str(job))
    assert resumed.returncode == 0
    progress = resumed.of_type(protocol.Progress)
    assert progress[0].done == saved and progress[0].message == "resuming" and progress[-1].done == 40
    record = json.loads((job / "ingest" / "record.json").read_text())
    assert record["resumed"] is True and record["outputs"]["photos_used"] == 40


def test_a_busy_job_is_refused(tmp_path, photo_factory):
    folder = tmp_path / "photos"
    photo_factory(folder, 3)
    job = tmp_path / "job"
    assert run_engine(*INGEST, "--job", str(job), "--photos", str(folder)).returncode == 0
    with open(job / ".lock", "a+") as lock:
        assert portable.try_lock(lock)
        busy = run_engine(*INGEST, "--job", str(job))
    assert busy.returncode == protocol.EXIT_FAILED and busy.error.code == "JOB_BUSY"
    assert busy.error.message.startswith("another engine (pid ")


def test_human_mode_prints_progress_and_no_protocol(tmp_path, photo_factory):
    folder = tmp_path / "photos"
    photo_factory(folder, 3)
    run = run_engine(*INGEST, "--job", str(tmp_path / "job"), "--photos", str(folder), json_mode=False)
    assert run.returncode == 0
    assert run.stdout == ""
    assert "== ingest" in run.stderr and "3/3" in run.stderr and "[####" in run.stderr
    assert "photos_used: 3" in run.stderr and '"v":' not in run.stderr
    failed = run_engine(*INGEST, "--job", str(tmp_path / "job2"), "--photos", str(tmp_path / "nope"), json_mode=False)
    assert failed.returncode == protocol.EXIT_FAILED
    assert f"error [PHOTOS_NOT_FOUND]: photo set 'nope': {tmp_path / 'nope'} does not exist" in failed.stderr
    assert "what to do: choose the folder that holds the photos" in failed.stderr


def test_bad_command_lines_exit_with_usage_code(tmp_path):
    assert run_engine(*INGEST, json_mode=False).returncode == protocol.EXIT_USAGE
    assert run_engine(*INGEST, "--job", str(tmp_path), "--preset", "ultra", json_mode=False).returncode == 2
    refused = run_engine(*INGEST, "--job", str(tmp_path), "--device", "gpu", json_mode=False)
    assert refused.returncode == protocol.EXIT_USAGE and refused.stdout == ""
    assert refused.stderr == (
        "python -m engine run: error: argument --device: invalid choice: 'gpu' (choose from "
        "'auto', 'cpu', 'cuda')\npython -m engine run --help lists the options and the values "
        "they take\n"
    )
    # with --json, argparse's refusal too is a protocol line, and the only line on stdout
    as_json = run_engine(*INGEST, "--job", str(tmp_path), "--bogus", "1")
    assert as_json.returncode == protocol.EXIT_USAGE and len(as_json.messages) == 1
    assert as_json.error.code == "BAD_COMMAND_LINE"
    assert as_json.error.message == "python -m engine: unrecognized arguments: --bogus 1"
    nothing = run_engine(*INGEST, "--job", str(tmp_path / "new"))
    assert nothing.returncode == protocol.EXIT_FAILED and nothing.error.code == "JOB_INVALID"
    assert nothing.error.hint == "add one or more --photos FOLDER (or NAME=FOLDER) arguments"


def test_stdout_closed_by_the_reader_cancels(tmp_path, slow_set):
    process = start_engine(*INGEST, "--job", str(tmp_path / "job"), "--photos", str(slow_set), "--preset", "high")
    read_until(process, lambda m: isinstance(m, protocol.Progress) and m.done >= 1)
    process.stdout.close()
    assert process.wait(timeout=10) == protocol.EXIT_CANCELLED


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("--field.optimizer", "sgd", "option field.optimizer must be one of adam, adamw, got 'sgd'"),
        ("--sfm.share-intrinsics", "bogus", "option sfm.share-intrinsics must be one of auto, yes, no, got 'bogus'"),
        (
            "--sfm.scale-bar-ids",
            "3",
            "the scale bar 3 / 0.0 m is not two different marker ids and a positive distance",
        ),
    ],
)
def test_a_bad_option_is_refused_before_any_stage_runs_from_the_command_line_and_the_job_file(
    tmp_path, photo_factory, option, value, message
):
    folder = tmp_path / "photos"
    photo_factory(folder, 3)
    job = tmp_path / "job"
    refused = run_engine(*INGEST, "--job", str(job), "--photos", str(folder), option, value)
    assert refused.returncode == protocol.EXIT_FAILED and refused.error.code == "JOB_INVALID"
    assert refused.error.message == message and not refused.of_type(protocol.Stage)
    # the same value written into an existing job's file by hand
    assert run_engine(*INGEST, "--job", str(job), "--photos", str(folder)).returncode == 0
    spec = json.loads((job / "job.json").read_text())
    stage, name = option[2:].split(".")
    spec["spec"]["overrides"] = {stage: {name.replace("-", "_"): value}}
    (job / "job.json").write_text(json.dumps(spec))
    from_file = run_engine(*INGEST, "--job", str(job))
    assert from_file.returncode == protocol.EXIT_FAILED and from_file.error.code == "JOB_INVALID"
    assert from_file.error.message == message
