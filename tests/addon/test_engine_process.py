"""The add-on drives the real engine process: Start, progress, cancel, crash, unregister."""

import json
import os
import signal
import time
from pathlib import Path

import bpy
import pytest
from conftest import PACKAGE, REPO, configure, describe, drain_until, make_photos


def _add_set(path: Path, name: str = "") -> None:
    assert bpy.ops.yingzao.photo_set_add(directory=str(path), name=name) == {"FINISHED"}


def test_start_runs_the_engine_through_sfm(addon, state, fountain):
    _add_set(fountain)
    state.run_until = "sfm"
    assert [(s.name, s.path) for s in state.photo_sets] == [("fountain-P11", str(fountain))]
    assert bpy.ops.yingzao.start() == {"FINISHED"}
    assert state.status == "RUNNING"
    seen = []

    def record():
        if state.total:
            seen.append((state.stage, state.done, state.total))

    drain_until(addon, lambda: state.status != "RUNNING", timeout=300, on_drain=record)
    assert state.status == "FINISHED", describe(state)
    assert state.stage == "sfm" and state.progress == 1.0
    assert state.device_found == "cpu"
    ingest_progress = [done for stage, done, total in seen if stage == "ingest"]
    assert len(set(ingest_progress)) >= 2, "no intermediate progress reached the scene"
    assert {s for s, _, _ in seen} == {"ingest", "sfm"}
    run = addon.engine_client.active_run()
    ingest_messages = [m for m in run.messages if type(m).__name__ == "Progress" and m.stage == "ingest"]
    assert ingest_messages[-1].done == ingest_messages[-1].total == 11
    assert Path(state.result_path) == Path(state.job_dir) / "sfm" / "sfm.json"
    manifest = json.loads(Path(state.result_path).read_text())
    assert manifest["sets"][0]["name"] == "fountain-P11" and manifest["sets"][0]["registered"] == 11
    texts = [m.text for m in state.messages]
    assert "sfm: registered 11" in texts and texts[-1].startswith("sfm: finished in ")
    assert state.status_text.startswith("Finished in ")

    # Start again: the engine skips the finished stages.
    assert bpy.ops.yingzao.start() == {"FINISHED"}
    drain_until(addon, lambda: state.status != "RUNNING")
    texts = [m.text for m in state.messages]
    assert state.status == "FINISHED" and texts[0] == "Engine 0.1.0 on cpu"
    assert "ingest: already done, skipped" in texts and "sfm: already done, skipped" in texts


def test_cancel_then_start_resumes(addon, state, slow_set):
    _add_set(slow_set, "many photos")
    state.preset = "high"
    state.run_until = "ingest"
    bpy.ops.yingzao.start()
    drain_until(addon, lambda: state.done >= 2)
    assert bpy.ops.yingzao.cancel() == {"FINISHED"}
    assert state.status == "CANCELLING"
    latency = drain_until(addon, lambda: state.status != "CANCELLING", timeout=10)
    assert state.status == "CANCELLED", describe(state)
    assert latency < 2.5
    assert state.status_text == "Cancelled during ingest; Start resumes from there"
    cancelled_at = state.done
    assert 2 <= cancelled_at < 40

    bpy.ops.yingzao.start()
    drain_until(addon, lambda: state.status != "RUNNING")
    assert state.status == "FINISHED", describe(state)
    run = addon.engine_client.active_run()
    first_progress = next(m for m in run.messages if type(m).__name__ == "Progress")
    assert first_progress.message == "resuming" and first_progress.done >= cancelled_at
    record = json.loads((Path(state.job_dir) / "ingest" / "record.json").read_text())
    assert record["resumed"] is True and record["outputs"]["photos_used"] == 40


def test_a_killed_engine_becomes_a_clear_error(addon, state, slow_set):
    _add_set(slow_set)
    state.preset = "high"
    state.run_until = "ingest"
    bpy.ops.yingzao.start()
    drain_until(addon, lambda: state.stage == "ingest")
    os.kill(addon.engine_client.active_run().process.pid, signal.SIGKILL)
    drain_until(addon, lambda: state.status != "RUNNING", timeout=10)
    assert state.status == "FAILED"
    assert state.error_code == "ENGINE_CRASHED" and state.error_code in addon.engine_client.protocol.CLIENT_ERROR_CODES
    assert state.error_message == "The engine stopped unexpectedly (killed by SIGKILL)"
    assert state.error_hint.startswith("It may have run out of memory") and "engine-stderr.log" in state.error_hint
    assert state.messages[-1].level == "ERROR"


def test_engine_errors_reach_the_panel(addon, state, tmp_path):
    folder = make_photos(tmp_path / "two", 2)
    _add_set(folder, "stele")
    bpy.ops.yingzao.start()
    drain_until(addon, lambda: state.status != "RUNNING")
    assert state.status == "FAILED" and state.error_code == "TOO_FEW_IMAGES"
    assert state.error_message == f"photo set 'stele' ({folder}) has 2 usable photos, at least 3 are needed"
    assert state.error_hint.startswith("add overlapping photos")


def test_start_refuses_what_cannot_work(addon, state, tmp_path):
    with pytest.raises(RuntimeError, match="Add at least one photo set"):
        bpy.ops.yingzao.start()
    assert state.status == "FAILED" and state.error_code == "NOT_STARTED"
    # every code the add-on reports by itself is registered beside the engine's
    for code, _, _ in (
        addon.engine_client.explain_exit(c, k, tmp_path / "log")
        for c, k in ((-9, False), (-15, True), (2, False), (7, False))
    ):
        assert code in addon.engine_client.protocol.CLIENT_ERROR_CODES
    item = state.photo_sets.add()
    item.name, item.path = "east wall", str(tmp_path / "gone")
    with pytest.raises(RuntimeError) as info:
        bpy.ops.yingzao.start()
    assert f"Photo set 'east wall': the folder {tmp_path / 'gone'} does not exist" in str(info.value)
    item.path = str(make_photos(tmp_path / "ok", 3))
    prefs = addon.extension.preferences()
    prefs.engine_python = str(tmp_path / "no-python")
    try:
        with pytest.raises(RuntimeError) as info:
            bpy.ops.yingzao.start()
        assert f"The engine is not set up ({tmp_path / 'no-python'} does not exist)" in str(info.value)
    finally:
        configure(addon)
    assert not addon.engine_client.is_running()


def test_photo_set_names(addon, state, fountain, tmp_path):
    _add_set(fountain)
    _add_set(fountain)
    _add_set(fountain, "east wall")
    assert [s.name for s in state.photo_sets] == ["fountain-P11", "fountain-P11 2", "east wall"]
    state.active_photo_set = 1
    assert bpy.ops.yingzao.photo_set_remove() == {"FINISHED"}
    assert [s.name for s in state.photo_sets] == ["fountain-P11", "east wall"]
    with pytest.raises(RuntimeError, match="is not a folder"):
        bpy.ops.yingzao.photo_set_add(directory=str(tmp_path / "missing"))


def test_a_file_saved_mid_run_says_the_engine_is_not_running(addon, state):
    state.status = "RUNNING"
    addon.engine_client.on_load_post()
    assert state.status == "CANCELLED"
    assert state.status_text.startswith("The engine is not running")


def test_setup_engine_refuses_politely_when_offline(addon, state):
    assert bpy.app.online_access is False
    with pytest.raises(RuntimeError, match="Online access is off"):
        bpy.ops.yingzao.setup_engine()
    assert addon.extension.preferences().setup_status == addon.engine_setup.OFFLINE_MESSAGE


def _run_setup(addon, **kwargs):
    setup = addon.engine_setup.start(**kwargs)
    start = time.monotonic()
    while addon.engine_setup.drain() is not None and time.monotonic() - start < 120:
        time.sleep(0.05)
    return setup


def test_setup_engine_creates_an_environment_records_it_and_repairs_and_removes_it(addon, tmp_path):
    # What the operator does once online access is allowed, with a requirements file that
    # needs no download and no torch step: a venv made by this Python, then pip over the file.
    engine_setup = addon.engine_setup
    requirements = tmp_path / "requirements.txt"
    requirements.write_text("# nothing to download in a test\n")
    env_dir = tmp_path / "engine-env"
    assert "does not exist" in engine_setup.environment_problem(env_dir, requirements)
    setup = _run_setup(addon, env_dir=env_dir, requirements=requirements, torch_build=None)
    assert setup.finished and setup.returncode == 0, setup.lines
    python = env_dir / "bin" / "python"
    assert python.is_file()
    prefs = addon.extension.preferences()
    assert prefs.setup_status == f"Engine ready: {python}" and prefs.setup_progress == 1.0
    record = engine_setup.read_record(env_dir)
    assert record["requirements_sha256"] == engine_setup.requirements_hash(requirements)
    assert engine_setup.environment_problem(env_dir, requirements) is None
    # another release's requirements: named before a run, and Repair installs into the same venv
    requirements.write_text("# a newer release\npip\n")
    assert "press 'Repair'" in engine_setup.environment_problem(env_dir, requirements)
    repaired = _run_setup(addon, env_dir=env_dir, requirements=requirements, torch_build=None, repair=True)
    assert repaired.returncode == 0 and repaired.total_steps == 1, repaired.lines  # no new venv
    assert engine_setup.environment_problem(env_dir, requirements) is None
    assert engine_setup.remove(env_dir) == f"Removed {env_dir}" and not env_dir.exists()
    assert engine_setup.remove(env_dir) == f"No engine environment at {env_dir}"


def test_setup_installs_the_chosen_torch_build_before_the_requirements(addon, tmp_path):
    steps = addon.engine_setup.setup_steps(tmp_path / "env", tmp_path / "req.txt", "CUDA", base_python="py")
    python = str(tmp_path / "env" / "bin" / "python")
    pip = [python, "-m", "pip", "install", "--progress-bar", "off", "--disable-pip-version-check"]
    assert steps == [
        ["py", "-m", "venv", str(tmp_path / "env")],
        [*pip, "torch==2.13.0", "--index-url", "https://download.pytorch.org/whl/cu128"],
        [*pip, "-r", str(tmp_path / "req.txt")],
    ]
    cpu = addon.engine_setup.setup_steps(tmp_path / "env", tmp_path / "req.txt", "CPU", create=False)
    assert [s[-1] for s in cpu] == ["https://download.pytorch.org/whl/cpu", str(tmp_path / "req.txt")]
    with_ray = addon.engine_setup.setup_steps(tmp_path / "env", tmp_path / "req.txt", "CPU", create=False, ray=True)
    assert with_ray[-1] == [*pip, "-r", str(tmp_path / "requirements-ray.txt")]  # Workers over 1
    assert (REPO / "engine" / addon.engine_setup.RAY_REQUIREMENTS).is_file()
    requirements = (REPO / "engine" / "requirements.txt").read_text()
    assert "torch==2.13.0" in requirements.splitlines()  # the same pin the torch step installs


def test_start_names_a_stale_setup_environment_before_the_engine_runs(addon, state, tmp_path):
    _add_set(make_photos(tmp_path / "photos", 3))
    prefs = addon.extension.preferences()
    env_dir = addon.engine_setup.managed_env_dir()
    (env_dir / "bin").mkdir(parents=True, exist_ok=True)
    (env_dir / "bin" / "python").write_text("")  # an interrupted set-up: an interpreter, no record
    saved, prefs.engine_python = prefs.engine_python, ""
    try:
        with pytest.raises(RuntimeError, match="has no record of a finished set-up .*press 'Repair'"):
            bpy.ops.yingzao.start()
        assert not (tmp_path / "job").exists()  # refused before anything was made
    finally:
        prefs.engine_python = saved
        addon.engine_setup.remove(env_dir)


def test_unregister_ends_a_running_engine(addon, state, slow_set):
    _add_set(slow_set)
    state.preset = "high"
    state.run_until = "ingest"
    bpy.ops.yingzao.start()
    drain_until(addon, lambda: state.stage == "ingest")
    pid = addon.engine_client.active_run().process.pid
    started = time.monotonic()
    bpy.ops.preferences.addon_disable(module=PACKAGE)
    assert time.monotonic() - started < 5
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # gone and reaped, not a zombie
    with pytest.raises(ProcessLookupError):
        os.killpg(pid, 0)  # nothing left of its process group either
    bpy.ops.preferences.addon_enable(module=PACKAGE)
    configure(addon)


def test_scale_fields_reach_the_engine_command_line(addon, state, tmp_path):
    item = state.photo_sets.add()
    item.name, item.path = "stele", str(make_photos(tmp_path / "stele", 3))
    python, job = Path("/engine/python"), Path("/jobs/j")
    build = addon.engine_client.build_command
    argv = build(python, job, state)
    assert "--sfm.marker-size-m" not in argv
    assert argv[argv.index("--workers") + 1] == "1" and argv[argv.index("--cluster") + 1] == ""  # always said
    state.workers = 3
    addon.extension.preferences().ray_cluster = " 10.0.0.5:6379 "
    argv = build(python, job, state)
    assert argv[argv.index("--workers") + 1] == "3" and argv[argv.index("--cluster") + 1] == "10.0.0.5:6379"
    state.workers, addon.extension.preferences().ray_cluster = 1, ""
    state.scale_source, state.marker_size_mm = "MARKERS", 150.0
    argv = build(python, job, state)
    assert argv[argv.index("--sfm.marker-size-m") + 1] == "0.15"
    state.scale_source, state.scale_bar_ids, state.scale_bar_mm = "SCALE_BAR", " 3, 7", 1250.0
    argv = build(python, job, state)
    assert argv[argv.index("--sfm.scale-bar-ids") + 1] == "3,7"
    assert argv[argv.index("--sfm.scale-bar-m") + 1] == "1.25"
    assert argv[argv.index("--photos") + 1] == f"stele={tmp_path / 'stele'}"
    state.scale_bar_ids = "3"
    with pytest.raises(RuntimeError, match="Scale bar marker IDs '3' must be two different numbers"):
        bpy.ops.yingzao.start()


def test_control_points_reach_the_engine_and_a_missing_file_is_refused(addon, state, tmp_path):
    item = state.photo_sets.add()
    item.name, item.path = "wall", str(make_photos(tmp_path / "wall", 3))
    python, job = Path("/engine/python"), Path("/jobs/j")
    build = addon.engine_client.build_command
    assert "--sfm.control-points" not in build(python, job, state)
    survey = tmp_path / "survey points.csv"
    survey.write_text("id,x,y,z\n4,1,2,3\n", encoding="utf-8")
    state.control_points, state.control_crs = str(survey), " EPSG:25833 "
    argv = build(python, job, state)
    assert argv[argv.index("--sfm.control-points") + 1] == str(survey)
    assert argv[argv.index("--sfm.control-crs") + 1] == "EPSG:25833"
    state.control_points = str(tmp_path / "gone.csv")
    with pytest.raises(RuntimeError, match=r"Control Points: .*gone\.csv is not a file; choose the survey's CSV"):
        bpy.ops.yingzao.start()
    state.control_points = ""


def test_a_sets_label_folder_reaches_the_engine_and_a_missing_one_is_refused(addon, state, tmp_path):
    item = state.photo_sets.add()
    item.name, item.path = "gate", str(make_photos(tmp_path / "gate", 3))
    build = addon.engine_client.build_command
    assert "--labels" not in build(Path("/engine/python"), Path("/jobs/j"), state)
    (tmp_path / "gate-labels").mkdir()
    item.labels = str(tmp_path / "gate-labels")
    argv = build(Path("/engine/python"), Path("/jobs/j"), state)
    assert argv[argv.index("--labels") + 1] == f"gate={tmp_path / 'gate-labels'}"
    item.labels = str(tmp_path / "no-such-labels")
    with pytest.raises(RuntimeError, match=r"Photo set 'gate': the label folder .*no-such-labels does not exist"):
        bpy.ops.yingzao.start()


def _job_is_a_users_folder(tmp_path, photos):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "exhibition.blend").write_bytes(b"BLENDER")
    return (
        "",
        str(tmp_path / "mine"),
        "",
        (
            f"Job Folder: {tmp_path / 'mine'} is not empty and not a Yingzao job (it "
            f"holds exhibition.blend); choose an empty folder, e.g. "
            f"{tmp_path / 'mine' / 'yingzao-job'}"
        ),
    )


def _job_is_a_file(tmp_path, photos):
    (tmp_path / "notes.txt").write_text("x")
    return "", str(tmp_path / "notes.txt"), "", f"Job Folder: {tmp_path / 'notes.txt'} is a file, not a folder"


def _job_is_the_photos(tmp_path, photos):
    return "", str(photos.parent), "", None  # the photos' own parent holds them


def _set_name_with_equals(tmp_path, photos):
    return "east=wall", "", "", "The photo set name 'east=wall' holds '='; use letters, digits, spaces and - _ . ( )"


def _set_name_with_dash(tmp_path, photos):
    return "-east", "", "", "The photo set name '-east' starts with '-'; start it with a letter or a digit"


def _abbreviated_option(tmp_path, photos):
    return (
        "",
        "",
        "--pres high",
        (
            "Engine Options: --pres is not a stage option; they are written --<stage>.<option> "
            "in full, e.g. --field.steps 3000 (python -m engine run --help)"
        ),
    )


def _option_without_stage(tmp_path, photos):
    return "", "", "--steps 3000", None


def _option_without_value(tmp_path, photos):
    return "", "", "--field.steps", "Engine Options: --field.steps has no value, e.g. --field.steps 3000"


@pytest.mark.parametrize(
    "case",
    [
        _job_is_a_users_folder,
        _job_is_a_file,
        _job_is_the_photos,
        _set_name_with_equals,
        _set_name_with_dash,
        _abbreviated_option,
        _option_without_stage,
        _option_without_value,
    ],
)
def test_start_refuses_what_the_engine_would_and_changes_nothing(addon, state, tmp_path, case):
    photos = make_photos(tmp_path / "site" / "stele", 3)
    name, job, options, message = case(tmp_path, photos)
    _add_set(photos, name or "stele")
    if job:
        state.job_dir = job
    state.engine_options = options
    before = sorted(tmp_path.rglob("*"))
    with pytest.raises(RuntimeError) as info:
        bpy.ops.yingzao.start()
    if message:
        assert message in str(info.value)
    assert state.status == "FAILED" and state.error_code == "NOT_STARTED"
    assert not addon.engine_client.is_running()
    assert sorted(tmp_path.rglob("*")) == before  # no job folder, no log, nothing of the user's touched


def test_a_negative_option_value_passes_the_panel_and_the_engine_checks_its_range(addon, state, tmp_path):
    _add_set(make_photos(tmp_path / "stele", 3))
    state.engine_options = "--field.steps -5"
    assert bpy.ops.yingzao.start() == {"FINISHED"}
    drain_until(addon, lambda: state.status != "RUNNING")
    assert state.status == "FAILED" and state.error_code == "JOB_INVALID"
    assert state.error_message == "option field.steps must be 1 to 10000000, got -5"


def test_each_set_shows_its_used_and_rejected_photos_after_the_ingest(addon, state, tmp_path):
    folder = make_photos(tmp_path / "photos", 3)
    (folder / "notes.jpg").write_text("not a photo")
    (folder / "empty.png").write_bytes(b"")
    _add_set(folder, "east wall")
    state.run_until = "ingest"
    assert bpy.ops.yingzao.start() == {"FINISHED"}
    drain_until(addon, lambda: state.status != "RUNNING", timeout=120)
    assert state.status == "FINISHED", describe(state)
    (photo_set,) = state.photo_sets
    assert (photo_set.photos_used, photo_set.photos_rejected) == (3, 2)
    assert photo_set.rejected_reasons == "1 empty, 1 not image"
