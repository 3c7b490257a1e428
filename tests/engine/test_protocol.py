"""The JSON-lines protocol: round trips and the exact refusal of bad lines."""

import json

import pytest

from engine.core import protocol
from engine.core.protocol import ProtocolError, decode, encode

EXAMPLES = [
    protocol.Hello("0.1.0", 1, "cuda:NVIDIA H100"),
    protocol.Stage("ingest", "started"),
    protocol.Stage("ingest", "finished", 12.5),
    protocol.Progress("ingest", 3, 11, "east wall: 0003.jpg", 4.2),
    protocol.Progress("sfm", 0, 0),
    protocol.Metric("sfm", "reprojection_error", 0.25, "px"),
    protocol.WarningMessage("PHOTO_REJECTED", "/p/a.jpg: the file is empty (0 bytes)"),
    protocol.Error("NO_IMAGES", "photo set 'x': /p holds no files", "copy photos", "Traceback ..."),
    protocol.Result("/job/ingest/ingest.json", "ingest"),
    protocol.Cancelled("ingest"),
]


@pytest.mark.parametrize("message", EXAMPLES, ids=lambda m: m.type)
def test_round_trip(message):
    line = encode(message)
    assert "\n" not in line
    payload = json.loads(line)
    assert payload["v"] == protocol.PROTOCOL_VERSION and payload["type"] == message.type
    assert decode(line) == message
    assert decode(line.encode("utf-8") + b"\n") == message


def test_every_type_has_an_example():
    assert {m.type for m in EXAMPLES} == set(protocol.MESSAGE_TYPES)


def test_unicode_survives():
    message = protocol.Progress("ingest", 1, 2, "东墙: 照片.jpg")
    assert decode(encode(message)).message == "东墙: 照片.jpg"


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ("", "empty line"),
        ("not json", "not JSON (Expecting value): not json"),
        ("[1, 2]", "not a JSON object: [1, 2]"),
        ('{"type": "hello"}', "protocol version None is not supported"),
        ('{"v": 2, "type": "cancelled", "stage": "x"}', "protocol version 2 is not supported"),
        ('{"v": 1, "type": "telemetry"}', "unknown message type 'telemetry'"),
        ('{"v": 1, "stage": "x"}', "unknown message type None"),
        ('{"v": 1, "type": "cancelled"}', "cancelled message lacks fields ['stage']"),
        ('{"v": 1, "type": "cancelled", "stage": "x", "why": 1}', "cancelled message has unknown fields ['why']"),
        (
            '{"v": 1, "type": "progress", "stage": "x", "done": "3", "total": 4}',
            "progress.done must be int, got str '3'",
        ),
        (
            '{"v": 1, "type": "progress", "stage": "x", "done": true, "total": 4}',
            "progress.done must be int, got bool True",
        ),
        (
            '{"v": 1, "type": "stage", "name": "x", "state": "paused"}',
            "stage.state must be one of ('started', 'skipped', 'finished'), got 'paused'",
        ),
        (
            '{"v": 1, "type": "metric", "stage": "x", "name": "n", "value": null}',
            "metric.value must be int or float, got NoneType None",
        ),
    ],
)
def test_bad_lines_are_refused_with_a_reason(line, expected):
    with pytest.raises(ProtocolError) as info:
        decode(line)
    assert str(info.value).startswith(expected)


def test_float_fields_take_integers_and_optional_fields_take_null():
    message = decode('{"v":1,"type":"progress","stage":"s","done":1,"total":2,"eta_s":null}')
    assert message.eta_s is None
    assert decode('{"v":1,"type":"metric","stage":"s","name":"n","value":3}').value == 3


def test_encode_refuses_foreign_objects_and_nan():
    with pytest.raises(TypeError):
        encode({"type": "hello"})
    with pytest.raises(ValueError):
        encode(protocol.Metric("s", "psnr", float("nan")))


def test_exit_codes_are_distinct():
    codes = [protocol.EXIT_OK, protocol.EXIT_FAILED, protocol.EXIT_USAGE, protocol.EXIT_CANCELLED]
    assert len(set(codes)) == 4 and protocol.EXIT_OK == 0


def test_a_failed_write_says_whether_the_disk_is_full_or_the_folder_is_read_only(tmp_path):
    import errno

    from engine.files import os_error

    full = os_error(OSError(errno.ENOSPC, "No space left on device"), tmp_path / "job.json")
    assert full.code == "DISK_FULL" and full.message == f"cannot write {tmp_path / 'job.json'}: the disk is full"
    locked = os_error(OSError(errno.EROFS, "Read-only file system"), tmp_path)
    assert locked.code == "NO_WRITE_ACCESS" and locked.message == f"cannot write {tmp_path}: Read-only file system"
    broken = os_error(OSError(errno.EIO, "I/O error"), tmp_path)  # a failing disk is named, never INTERNAL
    assert broken.code == "FILE_ERROR" and broken.message == f"cannot use {tmp_path}: I/O error (errno 5)"
    assert not set(protocol.CLIENT_ERROR_CODES) & set(protocol.ERROR_CODES)


def test_a_missing_file_and_a_missing_folder_to_write_into_are_told_apart(tmp_path):
    import errno

    from engine.files import os_error

    gone = os_error(FileNotFoundError(errno.ENOENT, "No such file or directory"), tmp_path / "job.json")
    assert gone.code == "PATH_MISSING"
    assert gone.message == f"{tmp_path / 'job.json'} does not exist (it was moved or deleted while the engine worked)"
    target = tmp_path / "pictures" / "a.png"
    never = os_error(FileNotFoundError(errno.ENOENT, "No such file or directory"), target)
    assert never.code == "PATH_MISSING"
    assert never.message == (
        f"cannot make {target}: the folder {tmp_path / 'pictures'} does not exist (it was never made, "
        "or it was moved or deleted while the engine worked)"
    )
    assert never.hint == "make the folder, or choose one that exists; then run again"


def test_the_guide_says_what_to_do_about_every_error_code():
    from pathlib import Path

    guide = (Path(__file__).resolve().parents[2] / "docs" / "guide.md").read_text(encoding="utf-8")
    section = guide.split("## Troubleshooting: every error code and what to do", 1)[1].split("\n## ", 1)[0]
    rows = {line.split("|")[1].strip().strip("`"): line for line in section.splitlines() if line.startswith("| `")}
    assert set(rows) == set(protocol.ERROR_CODES) | set(protocol.CLIENT_ERROR_CODES)
    assert all(len(line.split("|")[3].strip()) > 10 for line in rows.values())  # a real "what to do"


def test_the_readme_is_short_and_its_links_lead_somewhere():
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    readme = (root / "README.md").read_text(encoding="utf-8")
    assert len(readme.splitlines()) <= 250  # for a modeler; the reference is in docs/
    targets = re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", readme)
    assert {"docs/guide.md", "docs/benchmarks.md", "docs/design.md", "CHANGELOG.md"} <= set(targets)
    assert [t for t in targets if not (root / t).exists()] == []
