"""Survey control points: the CSV, the fit (left-out and check points), a synthetic set placed in a
survey grid by the sfm stage, and the package's frame entry."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import run_engine

from engine.core import protocol
from engine.core.geometry import Similarity
from engine.extract.report import frame_entry, with_survey_centroid
from engine.records import SetControl, SetScale, SfmSummary
from engine.sfm.control import ControlFileError, fit_control, origin_of, read_control_points
from tests.synthetic import render_scene

CONTROL_SIDE = 0.25
SPOTS = ((-0.9, -0.4), (0.9, -0.4), (-0.9, 0.9), (0.9, 0.9), (0.0, 0.3))  # markers 0-3 control, 4 check
TURN = np.radians(25.0)
SURVEY_R = np.array([[np.cos(TURN), -np.sin(TURN), 0], [np.sin(TURN), np.cos(TURN), 0], [0, 0, 1.0]])
SURVEY_T = np.array([500123.4, 5600567.8, 231.2])


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


# ---------------------------------------------------------------------- the file


def test_control_file_with_header_roles_and_comments(tmp_path):
    points = read_control_points(
        _write(
            tmp_path / "cp.csv", "# survey 2026-11\nID,E,N,H,Use\n4,500121.5,5600567.25,231.6\n8,1,2,3,check  # pin\n"
        )
    )
    assert [(p.id, p.xyz, p.role, p.line) for p in points.points] == [
        ("4", (500121.5, 5600567.25, 231.6), "control", 3),
        ("8", (1.0, 2.0, 3.0), "check", 4),
    ]
    assert points.points[0].marker == 4


def test_control_file_semicolons_with_decimal_commas_and_no_header(tmp_path):
    points = read_control_points(_write(tmp_path / "cp.csv", "5;12,5;-3,25;0,75\n6;1;2;3;CHECK\n"))
    assert [(p.id, p.xyz, p.role) for p in points.points] == [
        ("5", (12.5, -3.25, 0.75), "control"),
        ("6", (1.0, 2.0, 3.0), "check"),
    ]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("id,x,y,z\n4,1,2\n", "cp.csv, line 2: '4' needs three coordinates x, y, z in metres, got '1', '2', ''"),
        ("id,x,y,z\n4,1,2,3\n4,1,2,4\n", "cp.csv, line 3: point '4' is listed twice (first on line 2)"),
        ("4,1,2,3,spare\n", "cp.csv, line 1: role 'spare' of '4' is not one of control, check"),
        ("id,x,y,z\n", "holds a header but no points"),
        ("# nothing\n\n", "holds no points"),
        ("name,east,north\n", "does not name the column(s) z"),
    ],
)
def test_control_file_errors_name_the_line(tmp_path, text, message):
    with pytest.raises(ControlFileError) as info:
        read_control_points(_write(tmp_path / "cp.csv", text))
    assert message in str(info.value)


def test_missing_control_file_is_named(tmp_path):
    with pytest.raises(ControlFileError, match=r"control-point file .*absent\.csv does not exist"):
        read_control_points(tmp_path / "absent.csv")


def test_origin_is_whole_kilometres_only_for_large_coordinates():
    assert origin_of(np.array([[500123.4, 5600567.8, 231.2], [500125.0, 5600569.0, 233.0]])).tolist() == [
        500000.0,
        5601000.0,
        0.0,
    ]
    assert origin_of(np.array([[12.0, -40.0, 3.0]])).tolist() == [0.0, 0.0, 0.0]


# ---------------------------------------------------------------------- the fit


def _points(tmp_path: Path, rows: list[tuple[int, np.ndarray, str]]) -> "object":
    lines = ["id,x,y,z,role"] + [f"{i},{x:.7f},{y:.7f},{z:.7f},{role}" for i, (x, y, z), role in rows]
    return read_control_points(_write(tmp_path / "cp.csv", "\n".join(lines) + "\n"))


def _survey_points(n: int = 5) -> np.ndarray:
    corners = np.array([[-2.0, -1.0, 0.0], [2.0, -1.0, 0.0], [-2.0, 1.5, 0.1], [2.0, 1.5, 2.0], [0.3, 0.2, 1.0]])
    return corners[:n] @ SURVEY_R.T + SURVEY_T


def test_fit_recovers_the_similarity_and_reports_the_check_point(tmp_path):
    survey = _survey_points()
    control = _points(tmp_path, [(i, p, "check" if i == 4 else "control") for i, p in enumerate(survey)])
    origin = control.origin
    model_from_local = Similarity(0.37, np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))[0], np.ones(3))
    if np.linalg.det(model_from_local.rotation) < 0:
        model_from_local = Similarity(0.37, -model_from_local.rotation, np.ones(3))
    centres = {i: (model_from_local.apply((p - origin)[None])[0], 6) for i, p in enumerate(survey)}
    fit = fit_control(centres, control, 0.02)
    assert fit.local_from_model is not None and abs(fit.local_from_model.scale * 0.37 - 1) < 1e-7
    assert [p.role for p in fit.points] == ["control"] * 4 + ["check"]
    assert max(p.distance_m for p in fit.points) < 1e-5
    assert fit.rms("check") < 1e-5 and fit.points[4].views == 6


def test_a_moved_control_point_is_left_out_and_reported(tmp_path):
    survey = _survey_points()
    control = _points(tmp_path, [(i, p, "control") for i, p in enumerate(survey)])
    origin = control.origin
    centres = {i: (p - origin, 5) for i, p in enumerate(survey)}
    centres[2] = (centres[2][0] + np.array([0.0, 0.0, 0.3]), 5)  # marker 2 was moved 30 cm up
    fit = fit_control(centres, control, 0.02)
    roles = {p.id: p.role for p in fit.points}
    assert roles == {"0": "control", "1": "control", "2": "left out", "3": "control", "4": "control"}
    left = next(p for p in fit.points if p.id == "2")
    assert abs(left.residual_m[2] - 0.3) < 1e-6
    assert fit.rms("control") < 1e-5


def test_too_few_or_collinear_points_leave_the_set_in_its_own_frame(tmp_path):
    survey = _survey_points()
    control = _points(tmp_path, [(i, p, "control") for i, p in enumerate(survey)])
    origin = control.origin
    seen_two = {i: (survey[i] - origin, 3) for i in (0, 1)}
    fit = fit_control(seen_two, control, 0.02)
    assert fit.local_from_model is None
    assert fit.note == (
        "2 of the 5 control points were seen in two or more registered photos (three are needed); not seen: 2, 3, 4"
    )
    line = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0.001]]) @ SURVEY_R.T + SURVEY_T
    control = _points(tmp_path, [(i, p, "control") for i, p in enumerate(line)])
    fit = fit_control({i: (p - control.origin, 3) for i, p in enumerate(line)}, control, 0.02)
    assert fit.local_from_model is None and "lie on a line" in fit.note


# ---------------------------------------------------------------------- the package's frame


def _summary(control: SetControl | None, set_id: str = "wall") -> SfmSummary:
    return SfmSummary(
        set_id,
        set_id,
        10,
        10,
        1,
        "exhaustive",
        45,
        True,
        0.3,
        4.0,
        1000,
        "metres",
        SetScale("control points", 2.0),
        {},
        {},
        control,
    )


def test_frame_entry_and_survey_centroids():
    placed = SetControl("cp.csv", "EPSG:25833", (500000.0, 5601000.0, 0.0), True, ())
    entry = frame_entry([_summary(placed), _summary(None, "stele")])
    assert entry["crs"] == {
        "code": "EPSG:25833",
        "origin": [500000.0, 5601000.0, 0.0],
        "sets": ["wall"],
        "file": "cp.csv",
    }
    assert (
        entry["frame"]
        == "the control points' coordinates (EPSG:25833) less the origin; sets stele are in their own frames"
    )
    assert frame_entry([_summary(None)]) == {"frame": "z-up; one frame per photo set (sets are not aligned)"}
    joined = dataclasses.replace(_summary(None, "north"), scale=SetScale("joined to wall"))
    assert frame_entry([_summary(None), joined, _summary(None, "stele")]) == {
        "frame": "z-up; sets wall, north in the frame of set wall (joined by shared photos or markers); "
        "sets stele in their own frames"
    }
    assert frame_entry([_summary(None), joined]) == {
        "frame": "z-up; sets wall, north in the frame of set wall (joined by shared photos or markers)"
    }
    surveyed = frame_entry([_summary(placed), joined, _summary(None, "stele")])
    assert surveyed["crs"]["sets"] == ["wall", "north"]
    assert surveyed["frame"].endswith("less the origin; sets stele are in their own frames")
    row = with_survey_centroid({"centroid": [123.25, -432.5, 231.0]}, entry["crs"]["origin"])
    assert row["centroid_survey"] == [500123.25, 5600567.5, 231.0]
    assert "centroid_survey" not in with_survey_centroid({"centroid": [1.0, 2.0, 3.0]}, None)
    # the sfm summary keeps the fit through its JSON
    again = SfmSummary.from_json(json.loads(json.dumps(_summary(placed).to_json())))
    assert again.placed_by_control and again.control == placed


# ---------------------------------------------------------------------- a set placed by the sfm stage


@pytest.fixture(scope="module")
def control_scene(tmp_path_factory):
    folder = tmp_path_factory.mktemp("control")
    scene = render_scene(folder / "floor", marker_size=CONTROL_SIDE, marker_positions=SPOTS)
    survey = {m: SURVEY_R @ c.mean(0) + SURVEY_T for m, c in scene.markers.items()}
    return folder, scene, survey


def _control_csv(path: Path, survey: dict, moved: dict | None = None) -> Path:
    lines = ["id,x,y,z,role"]
    for m, p in survey.items():
        p = p + (moved or {}).get(m, 0.0)
        lines.append(f"{m},{p[0]:.4f},{p[1]:.4f},{p[2]:.4f},{'check' if m == 4 else 'control'}")
    return _write(path, "\n".join(lines) + "\n")


def _run_sfm(job: Path, photos: list[str], *options: str, timeout: float = 120):
    """The engine run to the sfm stage on ``photos`` (NAME=FOLDER each) with ``options``."""
    sets = [option for photo_set in photos for option in ("--photos", photo_set)]
    return run_engine("run", "--job", str(job), *sets, "--until", "sfm", *options, timeout=timeout)


def _camera_centres(job: Path, set_id: str) -> dict[str, np.ndarray]:
    """A set's registered cameras' centres, from its cameras.json."""
    cameras = json.loads((job / "sfm" / set_id / "cameras.json").read_text())["images"]
    poses = {c["name"]: np.array(c["cam_from_world"]) for c in cameras if c["registered"]}
    return {name: -m[:3, :3].T @ m[:3, 3] for name, m in poses.items()}


def test_sfm_places_a_set_in_the_survey_grid(tmp_path, control_scene):
    folder, scene, survey = control_scene
    csv_path = _control_csv(tmp_path / "control.csv", survey)
    job = tmp_path / "job"
    run = _run_sfm(
        job, [f"floor={folder / 'floor'}"], "--sfm.control-points", str(csv_path), "--sfm.control-crs", "EPSG:25833"
    )
    assert run.returncode == 0, run.stderr[-3000:]
    quality = json.loads((job / "sfm" / "floor" / "sfm.json").read_text())
    control = quality["control"]
    assert control["placed"] and control["crs"] == "EPSG:25833" and control["origin"] == [500000.0, 5601000.0, 0.0]
    assert quality["scale"]["source"] == "control points" and quality["units"] == "metres"
    assert [p["role"] for p in control["points"]] == ["control"] * 4 + ["check"]
    # measured 0.59 mm and 0.83 mm (synthetic 640x480 photos, 25 cm markers 2.5-3.5 m away)
    assert control["control_rms_m"] < 0.0015 and control["check_rms_m"] < 0.002
    metrics = {m.name: m for m in run.of_type(protocol.Metric)}
    assert metrics["check_rms"].unit == "mm" and metrics["check_rms"].value < 2.0
    # the cameras are where the survey grid (less the origin) puts them; measured 3.2 mm mean
    origin = np.array(control["origin"])
    errors = [
        np.linalg.norm(centre - (SURVEY_R @ scene.centers()[name] + SURVEY_T - origin))
        for name, centre in _camera_centres(job, "floor").items()
    ]
    assert np.mean(errors) < 0.008, errors


def test_a_mistyped_control_point_is_left_out_with_a_warning(tmp_path, control_scene):
    folder, _, survey = control_scene
    csv_path = _control_csv(tmp_path / "control.csv", survey, moved={3: np.array([0.0, 0.0, 0.25])})
    job = tmp_path / "job"
    run = _run_sfm(job, [f"floor={folder / 'floor'}"], "--sfm.control-points", str(csv_path))
    assert run.returncode == 0, run.stderr[-3000:]
    warnings = [w for w in run.of_type(protocol.WarningMessage) if w.code == "SFM_CONTROL_LEFT_OUT"]
    assert len(warnings) == 1 and warnings[0].message.startswith("floor: control point 3 was left out of the fit")
    control = json.loads((job / "sfm" / "floor" / "sfm.json").read_text())["control"]
    assert {p["id"]: p["role"] for p in control["points"]}["3"] == "left out"
    assert control["check_rms_m"] < 0.003


def test_a_bad_control_file_is_refused_before_any_work(tmp_path, control_scene):
    folder, _, _ = control_scene
    csv_path = _write(tmp_path / "control.csv", "id,x,y,z\n4,500121.9,5600567.1\n")
    job = tmp_path / "job"
    run = _run_sfm(job, [f"floor={folder / 'floor'}"], "--sfm.control-points", str(csv_path))
    assert run.returncode != 0 and run.error.code == "JOB_INVALID"
    assert run.error.message == (
        f"{csv_path}, line 2: '4' needs three coordinates x, y, z in metres, got '500121.9', '5600567.1', ''"
    )
    assert "marker number, x, y, z" in run.error.hint
    assert not (job / "sfm").exists()


def test_the_control_options_at_their_defaults_leave_the_sfm_fingerprint_as_before():
    from engine.config import SfmConfig, section_fingerprint_values

    plain = section_fingerprint_values(SfmConfig())
    assert not {"control_points", "control_crs", "control_tolerance_m"} & set(plain)
    placed = SfmConfig()
    placed.control_points, placed.control_tolerance_m = "survey.csv", 0.05
    values = section_fingerprint_values(placed)
    assert values["control_points"] == "survey.csv" and values["control_tolerance_m"] == 0.05
    assert "control_crs" not in values


# ---------------------------------------------------------------------- sets joined by shared markers


def _quads(centres: dict[int, tuple[float, float, float]]) -> dict[int, np.ndarray]:
    square = np.array([[-0.1, 0.1, 0], [0.1, 0.1, 0], [0.1, -0.1, 0], [-0.1, -0.1, 0]])
    return {m: np.asarray(c) + square for m, c in centres.items()}


def _turn() -> Similarity:
    turn = Similarity(0.5, np.linalg.qr(np.array([[1.0, 2, 0], [0, 1, 3], [1, 0, 1]]))[0], np.array([3.0, -1, 2]))
    return turn if np.linalg.det(turn.rotation) > 0 else Similarity(0.5, -turn.rotation, turn.translation)


def test_join_sets_by_shared_markers_and_say_why_a_set_stays_apart():
    from engine.sfm.site import SetEvidence, join_sets

    site = _quads({0: (0, 0, 0), 1: (2, 0, 0), 2: (0, 1.5, 0), 3: (2, 1.5, 0.5), 7: (5, 5, 0)})
    turn = _turn()
    b = {m: turn.apply(q) for m, q in site.items() if m in (0, 1, 2, 3)}
    c = {m: q for m, q in site.items() if m in (0, 7)}  # two shared: not enough
    sets = [
        SetEvidence("a", False, site),
        SetEvidence("b", False, b),
        SetEvidence("c", False, c),
        SetEvidence("d", False),
    ]
    frames = join_sets(sets, 3)
    (join,) = frames.joins
    assert (join.id, join.to, join.markers, join.photos) == ("b", "a", (0, 1, 2, 3), ()) and join.rms_m < 1e-9
    assert np.allclose(join.to_from_set, turn.inverse().matrix(), atol=1e-9)
    why = (
        "it shares 0 placed photo(s) (2 needed) and {} ArUco marker(s) (3 needed, not all on a line) with the sets "
        "in the site's frame; put two or three photos of the overlap in both sets, or photograph markers both sets see"
    )
    assert frames.separate == {"c": why.format(2), "d": why.format(0)}
    assert join_sets(sets[:2], 0).joins == ()
    # a set placed by control points is the site's frame, whichever comes first
    frames = join_sets([SetEvidence("b", False, b), SetEvidence("a", True, site)], 3)
    assert [(j.id, j.to) for j in frames.joins] == [("b", "a")]


def test_join_sets_by_shared_photos():
    from engine.sfm.site import SetEvidence, join_sets

    rng = np.random.default_rng(3)
    turn = _turn()  # set b's frame from a's
    photos_a, photos_b = {}, {}
    for k in range(3):
        r = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        r = r if np.linalg.det(r) > 0 else -r
        centre = rng.normal(size=3) * 2
        photos_a[f"hash{k}"] = (r, centre)
        photos_b[f"hash{k}"] = (r @ turn.rotation.T, turn.apply(centre[None])[0])  # the same camera, b's frame
    b_names = {f"hash{k}": f"IMG_{k}.JPG" for k in range(3)}
    frames = join_sets([SetEvidence("a", False, {}, photos_a), SetEvidence("b", False, {}, photos_b, b_names)], 3)
    (join,) = frames.joins
    assert join.photos == ("IMG_0.JPG", "IMG_1.JPG", "IMG_2.JPG") and join.markers == () and join.rms_m < 1e-9
    assert np.allclose(join.to_from_set, turn.inverse().matrix(), atol=1e-9)


def test_two_sets_of_one_scene_come_out_in_one_frame(tmp_path):
    from engine.core.geometry import align_similarity

    left = render_scene(
        tmp_path / "left", views=10, marker_size=CONTROL_SIDE, marker_positions=SPOTS, arc_deg=50, arc_centre_deg=-22
    )
    right = render_scene(
        tmp_path / "right", views=10, marker_size=CONTROL_SIDE, marker_positions=SPOTS, arc_deg=50, arc_centre_deg=22
    )
    job = tmp_path / "job"
    run = _run_sfm(job, [f"left={tmp_path / 'left'}", f"right={tmp_path / 'right'}"], timeout=240)
    assert run.returncode == 0, run.stderr[-3000:]
    site = json.loads((job / "sfm" / "site.json").read_text())
    assert [(j["id"], j["to"], j["markers"]) for j in site["joins"]] == [("right", "left", [0, 1, 2, 3, 4])]

    to_left = np.array(site["joins"][0]["to_from_set"])
    ours_left = _camera_centres(job, "left")
    ours_right = {n: to_left[:3, :3] @ c + to_left[:3, 3] for n, c in _camera_centres(job, "right").items()}
    truth = align_similarity(np.array(list(ours_left.values())), np.array([left.centers()[n] for n in ours_left]))
    errors = [np.linalg.norm(truth.apply(c[None])[0] - right.centers()[n]) for n, c in ours_right.items()]
    assert np.mean(errors) < 0.012, errors  # measured 5.9 mm: each set's markers triangulated from a 50-degree arc


FOUNTAIN = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "strecha" / "fountain-P11"


@pytest.mark.skipif(not FOUNTAIN.is_dir(), reason=f"the Strecha photos ({FOUNTAIN}) are absent")
def test_two_sets_of_real_photos_sharing_three_photos_come_out_in_one_frame(tmp_path):
    from engine.bench.ground_truth import read_strecha_scene
    from engine.core.geometry import align_similarity

    for name, numbers in (("fountain left", range(0, 7)), ("fountain right", range(4, 11))):
        (tmp_path / name).mkdir()
        for n in numbers:  # the photos are read from the shared data, linked, never copied
            (tmp_path / name / f"{n:04d}.jpg").symlink_to(FOUNTAIN / "images" / f"{n:04d}.jpg")
    job = tmp_path / "job"
    run = _run_sfm(
        job,
        [f"fountain left={tmp_path / 'fountain left'}", f"fountain right={tmp_path / 'fountain right'}"],
        timeout=400,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    site = json.loads((job / "sfm" / "site.json").read_text())
    (join,) = site["joins"]
    assert (join["id"], join["to"], sorted(join["photos"])) == (
        "fountain-right",
        "fountain-left",
        ["0004.png", "0005.png", "0006.png"],
    )
    truth = read_strecha_scene(FOUNTAIN)

    def true(name: str) -> np.ndarray:
        return truth[f"{Path(name).stem}.jpg"].center

    left, right = _camera_centres(job, "fountain-left"), _camera_centres(job, "fountain-right")
    to_left = np.array(join["to_from_set"])
    fit = align_similarity(np.array(list(left.values())), np.array([true(n) for n in left]))
    errors = [
        np.linalg.norm(fit.apply((to_left[:3, :3] @ c + to_left[:3, 3])[None])[0] - true(n)) for n, c in right.items()
    ]
    # measured 11.9 mm mean (27 mm for the photo furthest from the shared ones); each set alone: 4.3 and 4.9 mm
    assert np.mean(errors) < 0.025, errors
