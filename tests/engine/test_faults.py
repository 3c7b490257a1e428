"""The fault corpus (issue 32): what real users' folders, disks and hands do to the engine.

Every case runs the real CLI (``python -m engine``, or ``tests.fault_engine`` where a fault
is injected) and ends in either the right result or a registered error code with a hint,
never a traceback, never INTERNAL for something the user did, and never a user's file lost
(:func:`assert_clean`, :func:`snapshot`). The classes, each a table of cases:

- wrong-kind paths (a file where a folder goes, a folder under a file, logs that are folders);
- user folders in or as the job folder (refused, never deleted);
- names with spaces, quotes, parentheses and non-ASCII, through SfM and the whole pipeline;
- a full disk (a real tmpfs where the machine lets us mount one, an injected errno at each
  write helper everywhere), failed image encoders;
- kill -9 at each stage, then a resume that gives the same result;
- truncated and deleted outputs of each stage (the stage is redone, and says so);
- two and three simultaneous starts;
- every numeric option below and above its range and non-finite;
- all eight EXIF orientations against Pillow's ``exif_transpose``;
- huge and non-image files, read by their header alone.
"""

import dataclasses
import hashlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import INGEST, REPO, read_until, run_engine, start_engine

from engine import config
from engine.core import protocol
from engine.core.geometry import align_similarity
from engine.errors import EngineError

# The add-on tests' tiny pipeline: the whole pipeline on 12 photos of 400 x 300 in about a minute.
TINY = (
    "--field.steps 150 --field.batch-rays 1024 --field.s3im-patch-height 32 --field.levels 3 "
    "--field.finest-resolution 48 --field.eval-every 6 --field.eval-scale 0.25 --field.checkpoint-every 1000 "
    "--mesh.resolution 64 --mesh.depth-scale 0.25 --mesh.max-faces 4000 --texture.texels 150000 "
    "--texture.max-size 256 --depth.max-side 200 --depth.iterations 2 --depth.fine-iterations 1 "
    "--mesh.teach-steps 4 --ipsa.adapt-crop 128"
).split()
# What users name photos: spaces, copies of copies, quotes, non-ASCII, a name that differs only in '_'.
ODD_NAMES = [
    "IMG 0001.png",
    "IMG_0001.png",
    "Photo (2).png",
    "x (2).png",
    "门楼 东.png",
    'it\'s "quoted".png',
    "café – façade.png",
    "  leading space.png",
    "a,b;c.png",
    "#7 & more!.png",
    "UPPER.PNG",
    "ümlaut ß.png",
]
SET_NAME = "Portal (west) 门"


def assert_clean(run, *, code: str | None = None) -> None:
    """No traceback, every stdout line a protocol message (run_engine decodes them), and an
    error, if any, registered, not INTERNAL, with a hint; ``code`` when one is expected."""
    assert "Traceback" not in run.stderr, run.stderr[-3000:]
    if code is None:
        assert run.returncode == 0 and run.error is None, (run.error, run.stderr[-2000:])
        return
    assert run.returncode == protocol.EXIT_FAILED, (run.returncode, run.stdout[-2000:], run.stderr[-2000:])
    assert run.error is not None and run.error.code == code, run.error
    assert run.error.code in protocol.ERROR_CODES and run.error.code != "INTERNAL"
    assert run.error.hint


def snapshot(folder: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under ``folder`` (a user's files, to prove none is lost)."""
    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def fault_engine(*args: str, env: dict[str, str], timeout: float = 300):
    """Like run_engine, through tests.fault_engine with the fault named in ``env``."""
    from conftest import EngineRun

    done = subprocess.run(
        [sys.executable, "-m", "tests.fault_engine", *args, "--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
        stdin=subprocess.DEVNULL,
        env={**os.environ, **env},
    )
    return EngineRun(
        done.returncode, [protocol.decode(line) for line in done.stdout.splitlines()], done.stderr, done.stdout
    )


def states(run) -> dict[str, list[str]]:
    found: dict[str, list[str]] = {}
    for m in run.of_type(protocol.Stage):
        found.setdefault(m.name, []).append(m.state)
    return found


# ------------------------------------------------------------------ fixtures


@pytest.fixture(scope="session")
def odd_photos(tmp_path_factory) -> Path:
    """12 synthetic views (floor and wall, exact cameras) under the names users give photos,
    in a folder whose own name has spaces, parentheses and non-ASCII (read-only)."""
    from tests.synthetic import render_scene

    root = tmp_path_factory.mktemp("odd")
    scene = render_scene(root / "render", views=12, size=(400, 300), focal=350.0)
    folder = root / "Site photos (2) 门楼"
    folder.mkdir()
    for source, name in zip(sorted(scene.images.values()), ODD_NAMES):
        shutil.copy(source, folder / name)
    return folder


@pytest.fixture(scope="session")
def finished_job(tmp_path_factory, odd_photos) -> Path:
    """The whole tiny pipeline on the odd names, once per session (read-only: copy it)."""
    job = tmp_path_factory.mktemp("finished") / "job"
    run = run_engine("run", "--job", str(job), "--photos", f"{SET_NAME}={odd_photos}", *TINY, timeout=600)
    assert_clean(run)
    return job


def copy_job(finished: Path, tmp_path: Path) -> Path:
    job = tmp_path / "job"
    shutil.copytree(finished, job, symlinks=True)
    return job


# ------------------------------------------------------- names are data, not syntax


def test_odd_photo_names_go_through_sfm_and_the_whole_pipeline(finished_job, odd_photos):
    ingest = json.loads((finished_job / "ingest" / "ingest.json").read_text())
    photos = ingest["sets"][0]["photos"]
    assert sorted(p["source_name"] for p in photos) == sorted(ODD_NAMES)
    working = [Path(p["file"]).name for p in photos]
    assert len(set(working)) == 12 and all(n.isascii() and " " not in n and "(" not in n for n in working)
    assert {"IMG_0001.png", "IMG_0001-2.png", "Photo_2.png", "x_2.png", "photo.png"} <= set(working)
    cameras = json.loads((finished_job / "sfm" / ingest["sets"][0]["id"] / "cameras.json").read_text())
    assert sum(e["registered"] for e in cameras["images"]) == 12  # every odd name matched and registered
    manifest = json.loads((finished_job / "export" / "manifest.json").read_text())
    assert manifest["sets"][0]["name"] == SET_NAME and len(manifest["objects"]) >= 5
    assert {c.get("source_name") for c in manifest["cameras"]} <= set(ODD_NAMES) | {None}


def test_the_match_list_refuses_a_name_it_would_split():
    from engine.sfm.colmap import pair_list

    assert pair_list([("a.png", "b-2.png")]) == "a.png b-2.png\n"
    with pytest.raises(ValueError, match="'IMG 1.png' cannot go into COLMAP's match list"):
        pair_list([("IMG 1.png", "b.png")])


@pytest.mark.parametrize(
    ("stem", "working"),
    [
        ("IMG 0001", "IMG_0001"),
        ("x (2)", "x_2"),
        ("门楼 东", "photo"),
        ("café", "caf"),
        ("a.b", "a.b"),
        ("--x--", "x"),
        ('it\'s "q"', "it_s_q"),
    ],
)
def test_working_names(stem, working):
    from engine.stages.ingest import working_name

    assert working_name(stem) == working


@pytest.mark.parametrize(
    ("argument", "code", "message"),
    [
        ("=x={photos}", "JOB_INVALID", None),
        (
            "-east={photos}",
            "JOB_INVALID",
            "the photo set name '-east' starts with '-'; start it with a letter or a digit",
        ),
        (
            "a\tb={photos}",
            "JOB_INVALID",
            "the photo set name 'a\\tb' holds a control character (a tab or a line break)",
        ),
    ],
)
def test_set_names_the_command_line_cannot_carry_are_refused(tmp_path, photo_factory, argument, code, message):
    photos = tmp_path / "photos"
    photo_factory(photos, 3)
    run = run_engine(*INGEST, "--job", str(tmp_path / "job"), f"--photos={argument.format(photos=photos)}")
    if argument.startswith("=x="):  # '=x=PATH': no name before '=', so the whole text is a path
        assert_clean(run, code="PHOTOS_NOT_FOUND")
    else:
        assert_clean(run, code=code)
        assert run.error.message == message
    assert not (tmp_path / "job").exists()


# ----------------------------------------------------------------- wrong-kind paths


def _wrong_job_is_a_file(tmp, photos):
    (tmp / "job").write_text("my notes")
    return tmp / "job", "PATH_WRONG_KIND", "the job folder {job} is a file, not a folder"


def _wrong_job_under_a_file(tmp, photos):
    (tmp / "notes").write_text("my notes")
    return tmp / "notes" / "job", "PATH_WRONG_KIND", None


def _wrong_job_is_the_photos(tmp, photos):
    return photos, "JOB_FOLDER_NOT_EMPTY", "the job folder {job} holds the photos of set 'stele' ({photos})"


def _wrong_photos_in_the_job(tmp, photos):
    return photos.parent, "JOB_FOLDER_NOT_EMPTY", None


def _wrong_user_folder(tmp, photos):
    (tmp / "mine").mkdir()
    (tmp / "mine" / "drawing.blend").write_bytes(b"BLENDER")
    (tmp / "mine" / "texture").mkdir()
    return tmp / "mine", "JOB_FOLDER_NOT_EMPTY", None


def _wrong_foreign_job_json(tmp, photos):
    (tmp / "mine").mkdir()
    (tmp / "mine" / "job.json").write_text('{"jobs": ["survey 2019"]}')
    return tmp / "mine", "JOB_FOLDER_NOT_EMPTY", "the job folder {job} holds a job.json that is not a Yingzao job's"


@pytest.mark.parametrize(
    "case",
    [
        _wrong_job_is_a_file,
        _wrong_job_under_a_file,
        _wrong_job_is_the_photos,
        _wrong_photos_in_the_job,
        _wrong_user_folder,
        _wrong_foreign_job_json,
    ],
)
def test_a_job_folder_that_cannot_be_ours_is_refused_and_nothing_changes(tmp_path, photo_factory, case):
    photos = tmp_path / "stele"
    photo_factory(photos, 3)
    job, code, message = case(tmp_path, photos)
    before, paths = snapshot(tmp_path), sorted(tmp_path.rglob("*"))
    run = run_engine(*INGEST, "--job", str(job), "--photos", str(photos))
    assert_clean(run, code=code)
    if message:
        assert run.error.message == message.format(job=job, photos=photos)
    assert snapshot(tmp_path) == before  # nothing lost or changed
    assert sorted(tmp_path.rglob("*")) == paths  # and nothing added: no .lock, no job.json, no folder


@pytest.mark.parametrize("clutter", [".DS_Store", "Thumbs.db", "engine-stderr.log"])
def test_a_folder_with_only_desktop_clutter_or_the_add_ons_log_is_a_new_job(tmp_path, photo_factory, clutter):
    photos = tmp_path / "photos"
    photo_factory(photos, 3)
    (tmp_path / "job").mkdir()
    (tmp_path / "job" / clutter).write_text("x")
    assert_clean(run_engine(*INGEST, "--job", str(tmp_path / "job"), "--photos", str(photos)))


@pytest.mark.parametrize("log_name", ["events.jsonl", "engine.log"])
def test_a_log_that_cannot_be_written_is_done_without(tmp_path, photo_factory, log_name):
    photos = tmp_path / "photos"
    photo_factory(photos, 3)
    job = tmp_path / "job"
    assert_clean(run_engine(*INGEST, "--job", str(job), "--photos", str(photos)))
    (job / log_name).unlink()
    (job / log_name).mkdir()  # EISDIR on every write
    run = run_engine(*INGEST, "--job", str(job), "--ingest.max-side", "320")
    assert_clean(run)
    assert states(run) == {"ingest": ["started", "finished"]} and isinstance(run.messages[-1], protocol.Result)


def test_labels_that_are_a_file_and_a_stage_run_on_no_job(tmp_path, photo_factory):
    photos = tmp_path / "photos"
    photo_factory(photos, 3)
    (tmp_path / "labels.txt").write_text("x")
    run = run_engine(
        *INGEST, "--job", str(tmp_path / "job"), "--photos", str(photos), "--labels", str(tmp_path / "labels.txt")
    )
    assert_clean(run, code="PHOTOS_NOT_FOUND")
    alone = run_engine("sfm", "--job", str(tmp_path / "nothing"))
    assert_clean(alone, code="JOB_INVALID")
    assert not (tmp_path / "job").exists() and not (tmp_path / "nothing").exists()


# ------------------------------------------------- user folders inside a job folder


@pytest.mark.parametrize(("stage", "what"), [("export", "folder"), ("texture", "folder"), ("drafts", "file")])
def test_a_users_folder_where_a_stage_writes_is_refused_never_deleted(tmp_path, finished_job, stage, what):
    job = copy_job(finished_job, tmp_path)
    shutil.rmtree(job / stage)
    if what == "folder":
        (job / stage).mkdir()
        (job / stage / "exhibition.blend").write_bytes(b"BLENDER-v500")
    else:
        (job / stage).write_text("the client's notes")
    before = snapshot(job / stage) if what == "folder" else (job / stage).read_text()
    run = run_engine("run", "--job", str(job))
    assert_clean(run, code="JOB_FOLDER_CONFLICT")
    assert run.error.message == f"{job / stage} is not the engine's: the {stage} stage writes its outputs there"
    assert (snapshot(job / stage) if what == "folder" else (job / stage).read_text()) == before
    (job / stage).rename(tmp_path / "moved")  # the hint: move it away; then the run finishes
    again = run_engine("run", "--job", str(job))
    assert_clean(again)
    assert states(again)[stage] == ["started", "finished"]


# ------------------------------------------------------------------- damaged outputs

DAMAGE = [  # (stage, file glob inside the stage folder, what is done to it)
    ("ingest", "ingest.json", "truncate"),
    ("ingest", "images/*/*.png", "delete"),
    ("sfm", "*/cameras.json", "truncate"),
    ("ipsa", "*/probs/*.npz", "truncate"),
    ("depth", "*/maps/*.npz", "delete"),
    ("field", "*/field.pt", "truncate"),
    ("mesh", "*/mesh.npz", "truncate"),
    ("texture", "*/*.npz", "truncate"),
    ("drafts", "drafts.json", "truncate"),
    ("export", "manifest.json", "truncate"),
    ("export", "objects/*.glb", "delete"),
    ("sfm", "record.json", "truncate"),
]


@pytest.mark.parametrize(("stage", "pattern", "how"), DAMAGE)
def test_a_damaged_output_redoes_its_stage_and_says_so(tmp_path, finished_job, stage, pattern, how):
    job = copy_job(finished_job, tmp_path)
    target = sorted((job / stage).glob(pattern))[0]
    if how == "delete":
        target.unlink()
    else:
        data = target.read_bytes()
        target.write_bytes(data[: len(data) // 2])
    run = run_engine("run", "--job", str(job), timeout=300)
    assert_clean(run)
    warnings = [w for w in run.of_type(protocol.WarningMessage) if w.code == "OUTPUT_DAMAGED"]
    assert len(warnings) == 1 and str(target) in warnings[0].message
    assert warnings[0].message.endswith(f"; redoing the {stage} stage")
    done = states(run)
    assert done[stage] == ["started", "finished"]
    assert all(v == ["skipped"] for k, v in done.items() if k != stage), done  # the rest was whole
    assert target.is_file() and target.stat().st_size > 0
    record = json.loads((job / stage / "record.json").read_text())
    from engine.files import check_inventory

    assert check_inventory(job / stage, record["files"]) is None


def test_a_single_stage_on_damaged_inputs_names_the_file(tmp_path, finished_job):
    job = copy_job(finished_job, tmp_path)
    target = sorted((job / "mesh").glob("*/mesh.npz"))[0]
    target.write_bytes(b"PK\x03\x04")
    run = run_engine("texture", "--job", str(job), "--force")
    assert_clean(run, code="OUTPUT_DAMAGED")
    written = json.loads((job / "mesh" / "record.json").read_text())["files"][f"{target.parent.name}/mesh.npz"][0]
    assert run.error.message == (
        f"stage 'texture' reads the outputs of 'mesh', and {target} has 4 bytes, {written} were written"
    )


@pytest.mark.parametrize("with_photos", [True, False])
def test_a_damaged_job_file(tmp_path, finished_job, odd_photos, with_photos):
    job = copy_job(finished_job, tmp_path)
    text = (job / "job.json").read_text()
    (job / "job.json").write_text(text[: len(text) // 3])
    args = ["--photos", f"{SET_NAME}={odd_photos}", *TINY] if with_photos else []
    run = run_engine("run", "--job", str(job), *args)
    if with_photos:  # the command line says it all again: every stage is still current
        assert_clean(run)
        assert all(v == ["skipped"] for v in states(run).values()) and len(states(run)) == 9
    else:
        assert_clean(run, code="JOB_INVALID")
        assert run.error.hint.startswith("run again with the job's --photos")


# ------------------------------------------------------------- kill -9, then resume


def test_kill_9_at_each_stage_then_resume_gives_the_same_result(tmp_path, finished_job, odd_photos):
    job = tmp_path / "job"
    args = ("run", "--job", str(job), "--photos", f"{SET_NAME}={odd_photos}", *TINY)
    killed_in = []
    for stage in protocol_stages():
        process = start_engine(*args)
        try:  # at the stage's first progress (mid-work), or as it finishes when it reports none
            read_until(
                process,
                lambda m, s=stage: (
                    isinstance(m, protocol.Progress)
                    and m.stage == s
                    or isinstance(m, protocol.Stage)
                    and m.name == s
                    and m.state in ("finished", "skipped")
                    or isinstance(m, protocol.Result)
                ),
                timeout=300,
            )
        except AssertionError:
            pass  # the run ended first
        process.kill()  # SIGKILL: no handler runs, no checkpoint is saved beyond what is on disk
        process.wait(timeout=30)
        process.stdout.close(), process.stderr.close(), process.stdin.close()
        if process.returncode == -signal.SIGKILL:
            killed_in.append(stage)
        else:  # a fast last stage (export takes 0.1 s) may finish the run before the signal lands
            assert process.returncode == 0, process.returncode
    # every stage up to the texture was cut short (each reports progress or takes seconds)
    assert list(protocol_stages())[:7] == killed_in[:7], killed_in
    final = run_engine(*args, timeout=600)
    assert_clean(final)
    assert not list(job.glob(".*.partial")) and not list(job.glob(".*.stale"))
    same_result(job, finished_job)


def protocol_stages() -> tuple[str, ...]:
    from engine.core.names import STAGES

    return STAGES


def same_result(job: Path, reference: Path) -> None:
    """The resumed job's stages have the reference's fingerprints; its photos are the same
    bytes, and its cameras (after the best similarity: an unscaled frame is arbitrary), surface
    and labels agree within the run-to-run noise of the multi-threaded SfM (measured between
    two uninterrupted runs: 0.03 % of the camera spread, 1.1 % of the area, 14 or 15 objects of
    the same three labels)."""
    for stage in protocol_stages():
        ours, theirs = (json.loads((j / stage / "record.json").read_text()) for j in (job, reference))
        assert ours["fingerprint"] == theirs["fingerprint"], stage
    ours, theirs = (json.loads((j / "ingest" / "record.json").read_text())["files"] for j in (job, reference))
    assert {k: v for k, v in ours.items() if k.startswith("images/")} == {
        k: v for k, v in theirs.items() if k.startswith("images/")
    }
    set_id = json.loads((reference / "ingest" / "ingest.json").read_text())["sets"][0]["id"]

    def centres(j: Path) -> np.ndarray:
        cams = json.loads((j / "sfm" / set_id / "cameras.json").read_text())["images"]
        return np.array([e["center"] for e in sorted(cams, key=lambda e: e["name"]) if e["registered"]])

    a, b = centres(job), centres(reference)
    assert a.shape == b.shape == (12, 3)
    # an unscaled SfM frame is arbitrary up to a similarity (a redone SfM may start from another
    # pair): compare the cameras' layout, after the best similarity, and the area in that scale
    similarity = align_similarity(a, b)
    assert np.abs(similarity.apply(a) - b).max() < 0.01 * np.ptp(b, 0).max()
    area = [json.loads((j / "mesh" / set_id / "mesh.json").read_text())["area_scene_units"] for j in (job, reference)]
    assert abs(area[0] * similarity.scale**2 - area[1]) < 0.03 * area[1]
    labels = [
        sorted({o["label"] for o in json.loads((j / "export" / "report.json").read_text())["objects"]})
        for j in (job, reference)
    ]
    assert labels[0] == labels[1]


# ------------------------------------------------------------------- simultaneous starts


@pytest.mark.parametrize("count", [2, 3])
def test_simultaneous_starts_one_works_the_others_are_refused_and_change_nothing(tmp_path, slow_set, count):
    job = tmp_path / "job"
    processes = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "engine",
                *INGEST,
                "--job",
                str(job),
                "--photos",
                str(slow_set),
                "--ingest.max-side",
                str(1000 + i),
                "--json",
            ],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            stdin=subprocess.DEVNULL,
            text=True,
        )
        for i in range(count)
    ]
    outcomes = []
    for process in processes:
        out, err = process.communicate(timeout=300)
        assert "Traceback" not in err, err[-2000:]
        messages = [protocol.decode(line) for line in out.splitlines()]
        errors = [m for m in messages if isinstance(m, protocol.Error)]
        outcomes.append((process.returncode, errors[0].code if errors else None))
    winners = [i for i, (rc, _) in enumerate(outcomes) if rc == 0]
    assert all(o == (protocol.EXIT_FAILED, "JOB_BUSY") for i, o in enumerate(outcomes) if i not in winners), outcomes
    assert len(winners) >= 1 and any(code == "JOB_BUSY" for _, code in outcomes), outcomes
    spec = json.loads((job / "job.json").read_text())  # whole, and the winner's alone
    max_sides = {spec["spec"]["overrides"]["ingest"]["max_side"]}
    assert len(winners) == 1 and max_sides == {1000 + winners[0]}
    hellos = [line for line in (job / "events.jsonl").read_text().splitlines() if '"type":"hello"' in line]
    assert len(hellos) == 1  # a refused start wrote nothing into the job's event log
    assert not list(job.glob(".job.json.*.tmp"))


# ------------------------------------------------------------------------- full disk


def _mount_tmpfs(path: Path, megabytes: int) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    try:
        done = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={megabytes}m", "tmpfs", str(path)], capture_output=True, timeout=30
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0


def test_a_real_full_disk_is_named_and_the_run_resumes_once_there_is_room(tmp_path, photo_factory):
    photos = tmp_path / "photos"
    photo_factory(photos, 12, size=(1024, 768))
    disk = tmp_path / "disk"
    if not _mount_tmpfs(disk, 2):
        pytest.skip("cannot mount a tmpfs here (not root, or no mount permission): the injected faults below cover it")
    try:
        job = disk / "job"
        run = run_engine(*INGEST, "--job", str(job), "--photos", str(photos), "--ingest.max-side", "1024")
        assert_clean(run, code="DISK_FULL")
        assert run.error.message.endswith(": the disk is full") and str(job) in run.error.message
        subprocess.run(["mount", "-o", "remount,size=64m", str(disk)], check=True, timeout=30)
        again = run_engine(*INGEST, "--job", str(job))
        assert_clean(again)
        assert len(json.loads((job / "ingest" / "ingest.json").read_text())["sets"][0]["photos"]) == 12
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True, timeout=30)


# (Nth atomic write of an ingest run of 3 photos: 1 job.json, 2-4 the working images,
# 5 ingest.json, 6 the stage record; errno) -> the code the user sees
WRITE_FAULTS = [
    (1, "ENOSPC", "DISK_FULL"),
    (2, "ENOSPC", "DISK_FULL"),
    (4, "ENOSPC", "DISK_FULL"),
    (5, "ENOSPC", "DISK_FULL"),
    (6, "ENOSPC", "DISK_FULL"),
    (3, "EDQUOT", "DISK_FULL"),
    (2, "EACCES", "NO_WRITE_ACCESS"),
    (2, "EROFS", "NO_WRITE_ACCESS"),
    (2, "EIO", "FILE_ERROR"),
    (2, "ENAMETOOLONG", "PATH_TOO_LONG"),
    (5, "ENOTDIR", "PATH_WRONG_KIND"),
    (5, "ENOENT", "PATH_MISSING"),
]


@pytest.mark.parametrize(("nth", "name", "code"), WRITE_FAULTS)
def test_a_failed_write_anywhere_is_named_and_the_next_run_resumes(tmp_path, photo_factory, nth, name, code):
    photos = tmp_path / "photos"
    photo_factory(photos, 3)
    job = tmp_path / "job"
    before = snapshot(photos)
    run = fault_engine(
        *INGEST, "--job", str(job), "--photos", str(photos), env={"YZ_FAULT_WRITE": str(nth), "YZ_FAULT_ERRNO": name}
    )
    assert_clean(run, code=code)
    assert str(job) in run.error.message
    assert snapshot(photos) == before
    if nth == 1:  # job.json itself: a refused first start leaves no folder behind
        assert not job.exists()
    again = run_engine(*INGEST, "--job", str(job), "--photos", str(photos))
    assert_clean(again)
    assert len(json.loads((job / "ingest" / "ingest.json").read_text())["sets"][0]["photos"]) == 3


def test_an_image_encoder_that_fails_is_an_error_not_a_missing_file(tmp_path, photo_factory):
    photos = tmp_path / "photos"
    photo_factory(photos, 3)
    run = fault_engine(*INGEST, "--job", str(tmp_path / "job"), "--photos", str(photos), env={"YZ_FAULT_IMAGES": "1"})
    assert_clean(run, code="FILE_ERROR")
    assert run.error.message.startswith("cannot encode ") and ".png as .png" in run.error.message


# -------------------------------------------------------------------- option ranges


def _numeric_fields():
    for stage, cls in config.stage_sections().items():
        for spec in dataclasses.fields(cls):
            kind = config._field_type(spec)
            if kind in (int, float):
                yield stage, spec, kind


def _range_cases():
    for stage, spec, kind in _numeric_fields():
        lo, hi, lo_open = spec.metadata["range"]
        below = lo if lo_open else (lo - 1 if kind is int else lo - abs(lo) * 0.5 - 1e-3)
        yield pytest.param(stage, spec.name, below, id=f"{stage}.{spec.name}-below")
        yield pytest.param(stage, spec.name, hi + 1 if kind is int else hi * 2 + 1, id=f"{stage}.{spec.name}-above")
        if kind is float:
            yield pytest.param(stage, spec.name, float("nan"), id=f"{stage}.{spec.name}-nan")
            yield pytest.param(stage, spec.name, float("inf"), id=f"{stage}.{spec.name}-inf")


def test_every_numeric_option_has_a_range_and_its_default_is_inside():
    fields = list(_numeric_fields())
    assert len(fields) >= 85
    for stage, spec, _ in fields:
        assert "range" in spec.metadata, f"{stage}.{spec.name} has no range"
    for preset in config.PRESETS:
        config.build_config(preset)  # every preset's values are inside their ranges


@pytest.mark.parametrize(("stage", "name", "value"), list(_range_cases()))
def test_a_value_outside_its_range_is_refused_naming_the_option_and_the_range(stage, name, value):
    with pytest.raises(EngineError) as info:
        config.build_config("draft", {stage: {name: value}})
    spec = next(f for f in dataclasses.fields(config.stage_sections()[stage]) if f.name == name)
    value = config._field_type(spec)(value)  # as the option's type writes it: 0 -> 0.0 for a float
    option = f"{stage}.{name.replace('_', '-')}"
    assert info.value.code == "JOB_INVALID"
    if isinstance(value, float) and not math.isfinite(value):
        assert info.value.message == f"option {option} must be a finite number, got {value!r}"
    else:
        assert info.value.message == f"option {option} must be {config.describe_range(spec)}, got {value!r}"


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("--field.steps", "-5", "option field.steps must be 1 to 10000000, got -5"),
        ("--depth.window", "0", "option depth.window must be 3 to 63, odd, got 0"),
        ("--depth.window", "8", "option depth.window must be 3 to 63, odd, got 8"),
        ("--ingest.max-side", "0", "option ingest.max-side must be 256 to 20000, got 0"),
        ("--ingest.jpeg-quality", "-3", "option ingest.jpeg-quality must be 0 to 100, got -3"),
        ("--field.lr", "nan", "option field.lr must be a finite number, got nan"),
        ("--field.lr", "0", "option field.lr must be more than 0 up to 10, got 0.0"),
        ("--field.eval-every", "1", "field.eval_every 1 would hold every photo out of training"),
        ("--texture.min-size", "2048", "texture.min_size (2048) is more than texture.max_size (1024)"),
    ],
)
def test_a_bad_value_on_the_command_line_is_refused_before_anything_changes(
    tmp_path, photo_factory, option, value, message
):
    photos = tmp_path / "photos"
    photo_factory(photos, 3)
    job = tmp_path / "job"
    assert_clean(run_engine(*INGEST, "--job", str(job), "--photos", str(photos)))
    spec = (job / "job.json").read_bytes()
    run = run_engine(*INGEST, "--job", str(job), option, value)
    assert_clean(run, code="JOB_INVALID")
    assert run.error.message == message and not run.of_type(protocol.Stage)
    assert (job / "job.json").read_bytes() == spec and b"NaN" not in spec


def test_help_shows_the_ranges_and_abbreviations_are_refused(tmp_path):
    shown = subprocess.run(
        [sys.executable, "-m", "engine", "run", "--help"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "COLUMNS": "400"},
    )
    assert "side of the matching window in pixels (odd) (3 to 63, odd; default 7 before the preset)" in shown.stdout
    abbreviated = run_engine("run", "--job", str(tmp_path / "job"), "--photos", str(tmp_path), "--pres", "high")
    assert abbreviated.returncode == protocol.EXIT_USAGE and abbreviated.error.code == "BAD_COMMAND_LINE"
    assert "unrecognized arguments: --pres high" in abbreviated.error.message


# ------------------------------------------------------------------ EXIF orientation


@pytest.fixture(scope="session")
def oriented(tmp_path_factory):
    """One asymmetric photo saved with each EXIF orientation 1-8, through ingest once."""
    from PIL import Image

    root = tmp_path_factory.mktemp("exif")
    photos = root / "photos"
    photos.mkdir()
    rng = np.random.default_rng(3)
    blocks = (rng.random((10, 15, 3)) * 255).astype(np.uint8)  # 32 px blocks: a wrong turn is obvious
    pixels = np.kron(blocks, np.ones((32, 32, 1), np.uint8))  # [320, 480, 3]
    for orientation in range(1, 9):
        exif = Image.Exif()
        exif[0x0112] = orientation
        Image.fromarray(pixels).save(photos / f"o{orientation}.jpg", quality=95, exif=exif.tobytes())
    job = root / "job"
    assert_clean(run_engine(*INGEST, "--job", str(job), "--photos", str(photos), "--ingest.max-side", "480"))
    return photos, job


@pytest.mark.parametrize("orientation", range(1, 9))
def test_every_exif_orientation_is_upright_as_pillow_turns_it(oriented, orientation):
    import cv2
    from PIL import Image, ImageOps

    photos, job = oriented
    entry = next(
        p
        for p in json.loads((job / "ingest" / "ingest.json").read_text())["sets"][0]["photos"]
        if p["source_name"] == f"o{orientation}.jpg"
    )
    assert entry["orientation"] == orientation
    ours = cv2.cvtColor(cv2.imread(str(job / "ingest" / entry["file"])), cv2.COLOR_BGR2RGB)
    reference = np.asarray(ImageOps.exif_transpose(Image.open(photos / f"o{orientation}.jpg")).convert("RGB"))
    assert ours.shape == reference.shape
    assert np.abs(ours.astype(int) - reference.astype(int)).mean() < 3.0  # JPEG decoders differ by a unit or two


# ----------------------------------------------------------- huge and non-image files


MEMORY_LIMIT = 1536 << 20


def _png_header(width: int, height: int) -> bytes:
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
    return b"\x89PNG\r\n\x1a\n" + header + chunk(b"IDAT", zlib.compress(bytes(1000))[:50])  # cut short


@pytest.mark.parametrize(
    ("name", "make", "code", "reason"),
    [
        (
            "huge.jpg",
            lambda p: (p.write_bytes(b""), os.truncate(p, 3 << 30)),
            "NOT_IMAGE",
            "not an image: the content is not JPEG, PNG or TIFF",
        ),
        (
            "big-header.jpg",
            "jpeg-then-sparse",
            "TOO_LARGE",
            "the file is 3.0 GiB; photos of more than 2 GiB are not read (export it as JPEG or a smaller TIFF)",
        ),
        (
            "300mp.png",
            lambda p: p.write_bytes(_png_header(20000, 15000)),
            "TOO_LARGE",
            "20000x15000 px (300 MP) is more than ingest.max-megapixels (250 MP); downscale it, or raise "
            "--ingest.max-megapixels if the machine has the memory (about 10 bytes a pixel)",
        ),
        (
            "180mp.png",
            lambda p: p.write_bytes(_png_header(15000, 12000)),
            "TRUNCATED",
            "the file is truncated (the download or copy was cut short)",
        ),
        ("notes.jpg", lambda p: p.write_text("shopping list"), "NOT_IMAGE", None),
        ("empty.jpg", lambda p: p.write_bytes(b""), "EMPTY", "the file is empty (0 bytes)"),
    ],
)
def test_a_file_is_identified_by_its_header_before_it_is_read(tmp_path, photo_factory, name, make, code, reason):
    photos = tmp_path / "photos"
    photo_factory(photos, 3)
    target = photos / name
    if make == "jpeg-then-sparse":
        shutil.copy(sorted(photos.glob("p*.jpg"))[0], target)
        os.truncate(target, 3 << 30)
    else:
        make(target)
    from conftest import EngineRun

    def memory_limit() -> None:  # 1.5 GiB of address space: reading the 3 GiB file whole would fail
        import resource

        resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))

    process = subprocess.Popen(
        [sys.executable, "-m", "engine", *INGEST, "--job", str(tmp_path / "job"), "--photos", str(photos), "--json"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        stdin=subprocess.DEVNULL,
        text=True,
        preexec_fn=memory_limit,
    )
    out = process.stdout.read()
    process.stdout.close()
    _, status, usage = os.wait4(process.pid, 0)  # this child's own peak, not the session's largest
    process.returncode = os.waitstatus_to_exitcode(status)
    peak_mib = usage.ru_maxrss / 1024
    run = EngineRun(process.returncode, [protocol.decode(line) for line in out.splitlines()], "", out)
    assert_clean(run)
    rejected = json.loads((tmp_path / "job" / "ingest" / "ingest.json").read_text())["sets"][0]["rejected"]
    assert [(r["code"], Path(r["source"]).name) for r in rejected] == [(code, name)]
    if reason:
        assert rejected[0]["reason"] == reason
    assert peak_mib < 1024, f"ingest took {peak_mib:.0f} MiB"  # never the 3 GiB file whole


def test_a_kill_leaves_no_temporary_files_that_a_resume_trips_on(tmp_path, slow_set):
    job = tmp_path / "job"
    process = start_engine(*INGEST, "--job", str(job), "--photos", str(slow_set))
    read_until(process, lambda m: isinstance(m, protocol.Progress) and m.done >= 5, timeout=120)
    process.kill()
    process.wait(timeout=30)
    process.stdout.close(), process.stderr.close(), process.stdin.close()
    time.sleep(0.1)
    again = run_engine(*INGEST, "--job", str(job))
    assert_clean(again)
    assert json.loads((job / "ingest" / "record.json").read_text())["resumed"] is True
    assert not [p for p in job.rglob("*.tmp")]
