"""The ingest stage on real photos and on a corpus of bad inputs built here."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import INGEST, run_engine
from PIL import Image

from engine.core import protocol


def _ingest_manifest(job: Path) -> dict:
    return json.loads((job / "ingest" / "ingest.json").read_text())


def test_real_photo_set(tmp_path, fountain):
    job = tmp_path / "job"
    run = run_engine(*INGEST, "--job", str(job), "--photos", f"fountain={fountain}", "--preset", "draft")
    assert run.returncode == protocol.EXIT_OK, run.stderr
    manifest = _ingest_manifest(job)
    (photo_set,) = manifest["sets"]
    assert photo_set["name"] == "fountain" and photo_set["id"] == "fountain"
    assert len(photo_set["photos"]) == 11 and photo_set["rejected"] == []
    for photo in photo_set["photos"]:
        assert (photo["original_width"], photo["original_height"]) == (1536, 1024)
        assert (photo["width"], photo["height"]) == (1024, 683)
        assert photo["scale"] == pytest.approx(1024 / 1536)
        image = cv2.imread(str(job / "ingest" / photo["file"]))
        assert image.shape == (683, 1024, 3)
        assert Path(photo["source"]).parent == fountain.resolve()
    # The working image is the original, downscaled: compare against our own resize.
    first = photo_set["photos"][0]
    original = cv2.imread(first["source"])
    expected = cv2.resize(original, (1024, 683), interpolation=cv2.INTER_AREA)
    stored = cv2.imread(str(job / "ingest" / first["file"]))
    assert np.abs(stored.astype(int) - expected.astype(int)).max() <= 1
    metrics = {m.name: m.value for m in run.of_type(protocol.Metric)}
    assert metrics == {"photos_used": 11, "photos_rejected": 0}
    assert [p.done for p in run.of_type(protocol.Progress)][-1] == 11


def _bad_corpus(folder: Path, photo_factory) -> dict[str, tuple[str, str]]:
    """Writes the corpus; returns {file name: (expected status or code, reason prefix)}."""
    good = photo_factory(folder, 3, size=(640, 480))
    expected = {p.name: ("used", "") for p in good}
    (folder / "notes.jpg").write_text("these are not the photos you are looking for\n")
    expected["notes.jpg"] = ("NOT_IMAGE", "not an image: the content is not JPEG, PNG or TIFF")
    (folder / "empty.png").write_bytes(b"")
    expected["empty.png"] = ("EMPTY", "the file is empty (0 bytes)")
    data = good[0].read_bytes()
    (folder / "truncated.jpg").write_bytes(data[: len(data) // 2])
    expected["truncated.jpg"] = ("TRUNCATED", "the file is truncated (the download or copy was cut short)")
    shutil.copy(good[1], folder / "q001-copy.jpg")
    expected["q001-copy.jpg"] = ("DUPLICATE", "duplicate of p001.jpg (same content)")
    # The same pixels saved as PNG are a duplicate too.
    cv2.imwrite(str(folder / "p002.png"), cv2.imread(str(good[2])))
    expected["p002.png"] = ("DUPLICATE", "duplicate of p002.jpg (same content)")
    small = np.full((100, 100, 3), 128, np.uint8)
    cv2.imwrite(str(folder / "thumb.jpg"), small)
    expected["thumb.jpg"] = ("TOO_SMALL", "100x100 px is too small; the short side must be at least 256 px")
    deep = np.zeros((300, 400, 3), np.uint16)
    deep[..., 0], deep[..., 1], deep[..., 2] = 65535, 1000, 51400  # BGR on disk: R=51400
    deep[:150, :200] = 0
    cv2.imwrite(str(folder / "deep16.png"), deep)
    expected["deep16.png"] = ("used", "")
    # Stored landscape 600x400 with the red quadrant top-left; EXIF says "rotate 90 CW".
    stored = np.zeros((400, 600, 3), np.uint8)
    stored[:200, :300] = (255, 0, 0)
    stored[200:, 300:] = (0, 0, 255)
    exif = Image.Exif()
    exif[0x0112] = 6
    exif[0x010F], exif[0x0110] = "Canon", "EOS 5D Mark II"
    sub = exif.get_ifd(0x8769)
    sub[0x920A], sub[0xA405] = 24.0, 38
    Image.fromarray(stored).save(folder / "rotated.jpg", exif=exif.tobytes(), quality=95)
    expected["rotated.jpg"] = ("used", "")
    return expected


def test_bad_inputs_get_one_reason_each(tmp_path, photo_factory):
    folder = tmp_path / "east wall"
    expected = _bad_corpus(folder, photo_factory)
    job = tmp_path / "job"
    run = run_engine(*INGEST, "--job", str(job), "--photos", f"East Wall={folder}")
    assert run.returncode == protocol.EXIT_OK, run.stderr
    (photo_set,) = _ingest_manifest(job)["sets"]
    assert photo_set["id"] == "east-wall"
    got = {Path(p["source"]).name: ("used", "") for p in photo_set["photos"]}
    got.update({Path(r["source"]).name: (r["code"], r["reason"]) for r in photo_set["rejected"]})
    assert got == expected
    warnings = {w.message for w in run.of_type(protocol.WarningMessage) if w.code == "PHOTO_REJECTED"}
    assert warnings == {f"{folder / name}: {reason}" for name, (code, reason) in expected.items() if code != "used"}
    metrics = {m.name: m.value for m in run.of_type(protocol.Metric)}
    assert metrics == {"photos_used": 5, "photos_rejected": 6}

    photos = {Path(p["source"]).name: p for p in photo_set["photos"]}
    deep = photos["deep16.png"]
    assert deep["bit_depth"] == 16
    pixels = cv2.imread(str(job / "ingest" / deep["file"]))[..., ::-1]  # RGB
    assert tuple(pixels[200, 300]) == (200, 4, 255)  # 51400/257, 1000/257, 65535/257
    assert tuple(pixels[10, 10]) == (0, 0, 0)

    rotated = photos["rotated.jpg"]
    assert rotated["orientation"] == 6
    assert (rotated["width"], rotated["height"]) == (400, 600)
    assert (rotated["camera_make"], rotated["camera_model"]) == ("Canon", "EOS 5D Mark II")
    assert rotated["focal_mm"] == 24.0 and rotated["focal_35mm"] == 38.0
    assert rotated["focal_px"] == pytest.approx(38 * 600 / 36)
    upright = cv2.imread(str(job / "ingest" / rotated["file"]))[..., ::-1]
    # Rotating 90 degrees clockwise moves the top-left quadrant to the top right.
    assert upright[100, 300, 0] > 200 and upright[100, 300, 2] < 50
    assert upright[500, 100, 2] > 200 and upright[500, 100, 0] < 50
    assert upright[100, 100].max() < 50


def test_tiff_8_and_16_bit(tmp_path, photo_factory):
    folder = tmp_path / "tiffs"
    photo_factory(folder, 2)
    gray16 = (np.linspace(0, 65535, 512 * 384).reshape(384, 512)).astype(np.uint16)
    cv2.imwrite(str(folder / "scan16.tif"), gray16)
    rgb8 = cv2.imread(str(next(folder.glob("*.jpg"))))
    cv2.imwrite(str(folder / "scan8.tiff"), cv2.flip(rgb8, 1))
    job = tmp_path / "job"
    run = run_engine(*INGEST, "--job", str(job), "--photos", str(folder))
    assert run.returncode == 0, run.stderr
    photos = {Path(p["source"]).name: p for p in _ingest_manifest(job)["sets"][0]["photos"]}
    assert photos["scan16.tif"]["format"] == "TIFF" and photos["scan16.tif"]["bit_depth"] == 16
    assert photos["scan8.tiff"]["bit_depth"] == 8
    stored = cv2.imread(str(job / "ingest" / photos["scan16.tif"]["file"]), cv2.IMREAD_UNCHANGED)
    assert stored.dtype == np.uint8 and stored[-1, -1, 0] == 255 and stored[0, 0, 0] == 0


def test_empty_folder(tmp_path):
    folder = tmp_path / "nothing here"
    folder.mkdir()
    run = run_engine(*INGEST, "--job", str(tmp_path / "job"), "--photos", str(folder))
    assert run.returncode == protocol.EXIT_FAILED
    assert run.error.code == "NO_IMAGES"
    assert run.error.message == f"photo set 'nothing here': {folder} holds no files"
    assert "JPEG, PNG or TIFF" in run.error.hint


def test_missing_folder(tmp_path):
    folder = tmp_path / "typo"
    run = run_engine(*INGEST, "--job", str(tmp_path / "job"), "--photos", f"wall={folder}")
    assert run.returncode == protocol.EXIT_FAILED
    assert (run.error.code, run.error.message) == ("PHOTOS_NOT_FOUND", f"photo set 'wall': {folder} does not exist")


def test_too_few_usable_photos(tmp_path, photo_factory):
    folder = tmp_path / "stele"
    photos = photo_factory(folder, 2)
    shutil.copy(photos[0], folder / "again.jpg")
    (folder / "readme.txt").write_text("hello")
    run = run_engine(*INGEST, "--job", str(tmp_path / "job"), "--photos", str(folder))
    assert run.returncode == protocol.EXIT_FAILED
    assert run.error.code == "TOO_FEW_IMAGES"
    assert run.error.message == (
        f"photo set 'stele' ({folder}) has 2 usable photos, at least 3 are needed; rejected: 1 duplicate, 1 not image"
    )
    assert run.error.hint.startswith("add overlapping photos")


def test_several_sets_and_duplicates_across_sets(tmp_path, photo_factory):
    east, west = tmp_path / "east" / "images", tmp_path / "west"
    photos = photo_factory(east, 3)
    photo_factory(west, 3, prefix="w", offset=3)
    shutil.copy(photos[0], west / "shared.jpg")
    job = tmp_path / "job"
    run = run_engine(*INGEST, "--job", str(job), "--photos", str(east), "--photos", f"West side={west}")
    assert run.returncode == 0, run.stderr
    sets = _ingest_manifest(job)["sets"]
    summary = [(s["id"], s["name"], len(s["photos"])) for s in sets]
    assert summary == [("east", "east", 3), ("west-side", "West side", 4)]
    cross = [w.message for w in run.of_type(protocol.WarningMessage) if w.code == "DUPLICATE_ACROSS_SETS"]
    assert cross == [
        f"{west / 'shared.jpg'} is also in photo set 'east' (two or more such photos, placed in both, "
        "join the sets into one frame)"
    ]


def test_two_sets_with_one_name_are_refused(tmp_path, photo_factory):
    a, b = tmp_path / "a", tmp_path / "b"
    photo_factory(a, 3)
    photo_factory(b, 3, offset=3)
    run = run_engine(*INGEST, "--job", str(tmp_path / "job"), "--photos", f"wall={a}", "--photos", f"Wall={b}")
    assert run.returncode == protocol.EXIT_FAILED and run.error.code == "DUPLICATE_SET_NAME"
