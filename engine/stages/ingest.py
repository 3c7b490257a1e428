"""Stage ``ingest``: read every photo set into working images the later stages trust.

Per photo: let Pillow identify the file from its header alone (a non-image or a photo
too large for memory is refused before its bytes are read), read the bytes once (their
SHA-256 finds duplicates), let Pillow fully decode them (which catches truncated
files), read EXIF
(orientation, focal length, camera), decode the pixels with OpenCV at their real bit
depth (8 or 16 bit), apply the EXIF orientation, reject what is too small or a
duplicate, downscale to the preset's working size and store the result. Each photo
that cannot be used gets exactly one reason; the job goes on with the others.

The working images get names that any tool takes whole (:func:`working_name`: ASCII
letters, digits, ``_ - .``): ``IMG 0001.jpg`` becomes ``IMG_0001.png``, and the user's
own name stays in ``source_name``. COLMAP's match list, for one, splits at spaces.

Outputs in ``ingest/``: ``images/<set id>/<name>.png`` (or .jpg) and ``ingest.json``
with, per photo, the source path, sizes, scale factor, focal length and hashes.
Resumable: every processed photo is appended to ``photos.jsonl`` in the partial
folder, and a resumed run skips those.
"""

import hashlib
import io
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .. import files
from ..config import IngestConfig
from ..errors import EngineError
from ..records import IngestJournal, IngestPhoto, IngestRecord, IngestSet, JournalLine, RejectedPhoto, StageOutcome
from ..reporting import StageProgress

if TYPE_CHECKING:
    from ..job import Job

NAME = "ingest"
VERSION = 2  # bump when the outputs for the same inputs change (2: working names, orientation 7)
DEPENDS: tuple[str, ...] = ()

# Decoding is bounded by ingest.max-megapixels, not by Pillow's decompression-bomb guard
# (which refused a 180 MP photo as a "broken header").
_MAX_FILE_BYTES = 2 << 30
SUPPORTED_FORMATS = {"JPEG": "JPEG", "MPO": "JPEG", "PNG": "PNG", "TIFF": "TIFF"}

# EXIF tags (TIFF/EXIF 2.3 numbering).
_ORIENTATION = 0x0112
_MAKE = 0x010F
_MODEL = 0x0110
_EXIF_IFD = 0x8769
_FOCAL_LENGTH = 0x920A
_FOCAL_35MM = 0xA405


@dataclass
class Rejected(Exception):
    """A photo that cannot be used, with a code and one human reason."""

    code: str  # EMPTY, NOT_IMAGE, TRUNCATED, UNREADABLE, TOO_SMALL, TOO_LARGE, DUPLICATE
    reason: str


def list_files(folder: Path) -> list[Path]:
    """The candidate files of a photo set: regular, not hidden, sorted by name."""
    return sorted(
        (p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")),
        key=lambda p: p.name,
    )


def check_folders(job: "Job") -> dict[str, list[Path]]:
    """{set id: files}; PHOTOS_NOT_FOUND or NO_IMAGES for a folder that cannot work."""
    files: dict[str, list[Path]] = {}
    for photo_set in job.spec.photo_sets:
        folder = Path(photo_set.path)
        if not folder.is_dir():
            raise EngineError(
                "PHOTOS_NOT_FOUND",
                f"photo set {photo_set.name!r}: {folder} "
                + ("is a file, not a folder" if folder.exists() else "does not exist"),
                "choose the folder that holds the photos",
            )
        found = list_files(folder)
        if not found:
            raise EngineError(
                "NO_IMAGES",
                f"photo set {photo_set.name!r}: {folder} holds no files",
                "copy the photos (JPEG, PNG or TIFF) into the folder, or choose another folder",
            )
        files[photo_set.id] = found
    return files


def inputs(job: "Job", cfg: IngestConfig) -> dict[str, Any]:
    """What the stage's outputs depend on: every candidate file's name, size and mtime."""
    found = check_folders(job)
    return {
        "sets": [
            {
                "id": s.id,
                "name": s.name,
                "path": s.path,
                "files": [[p.name, st.st_size, st.st_mtime_ns] for p in found[s.id] for st in [p.stat()]],
            }
            for s in job.spec.photo_sets
        ]
    }


@dataclass(frozen=True)
class Exif:
    """What the ingest uses of a photo's EXIF (defaults where a tag is absent or unreadable)."""

    orientation: int = 1  # EXIF orientation, 1-8
    focal_mm: float | None = None
    focal_35mm: float | None = None  # the 35 mm equivalent focal length
    make: str = ""
    model: str = ""


@dataclass(frozen=True)
class PhotoFacts:
    """What reading a photo tells of it, before its working copy is made."""

    format: str
    bit_depth: int
    width: int  # upright, in pixels
    height: int
    exif: Exif
    sha256: str  # of the file's bytes
    pixel_sha256: str  # of its upright pixels

    @property
    def focal_px(self) -> float | None:
        """The focal length in pixels of the upright photo, from the 35 mm equivalent (whose frame's
        long side is 36 mm); None without one."""
        return self.exif.focal_35mm * max(self.width, self.height) / 36.0 if self.exif.focal_35mm else None

    def photo(self, source: Path, file: str, width: int, height: int, scale: float) -> IngestPhoto:
        """The record of this photo taken, its working copy ``file`` (relative to the ingest folder)
        ``width`` x ``height`` at ``scale`` of its size."""
        return IngestPhoto(
            source=str(source),
            source_name=source.name,
            format=self.format,
            bit_depth=self.bit_depth,
            original_width=self.width,
            original_height=self.height,
            orientation=self.exif.orientation,
            focal_mm=self.exif.focal_mm,
            focal_35mm=self.exif.focal_35mm,
            camera_make=self.exif.make,
            camera_model=self.exif.model,
            sha256=self.sha256,
            pixel_sha256=self.pixel_sha256,
            file=file,
            width=width,
            height=height,
            scale=scale,
            focal_px=None if self.focal_px is None else self.focal_px * scale,
        )


def run(job: "Job", cfg: IngestConfig, progress: StageProgress) -> StageOutcome:
    found = check_folders(job)
    checkpoint = progress.workdir / IngestJournal.FILE
    done = IngestJournal.read(checkpoint) if progress.resumed and checkpoint.exists() else {}
    total = sum(len(f) for f in found.values())
    progress.update(len(done), total, "resuming" if done else "reading photos")
    with files.user_paths(checkpoint), open(checkpoint, "a", encoding="utf-8") as journal:
        for photo_set in job.spec.photo_sets:
            out_dir = progress.workdir / "images" / photo_set.id
            out_dir.mkdir(parents=True, exist_ok=True)
            seen: dict[str, str] = {}
            for entry in done.values():
                if entry.set == photo_set.id and entry.photo is not None:
                    seen[entry.photo.sha256] = seen[entry.photo.pixel_sha256] = entry.source_name
            for path in found[photo_set.id]:
                if (photo_set.id, path.name) in done:
                    continue
                progress.check()
                entry = _ingest_photo(path, photo_set.id, out_dir, progress.workdir, cfg, seen)
                IngestJournal.append(journal, entry)
                done[(photo_set.id, path.name)] = entry
                progress.update(len(done), total, f"{photo_set.name}: {path.name}")

    manifest = _manifest(job, found, done)
    for s in manifest.sets:
        for r in s.rejected:
            progress.warn("PHOTO_REJECTED", f"{r.source}: {r.reason}")
    _check_counts(job, manifest, cfg)
    _warn_cross_set_duplicates(manifest, progress)
    progress.metric("photos_used", manifest.used)
    progress.metric("photos_rejected", manifest.rejected)
    manifest.write(progress.workdir)
    checkpoint.unlink()
    return StageOutcome(IngestRecord.FILE, {"photos_used": manifest.used, "photos_rejected": manifest.rejected})


def _ingest_photo(
    path: Path, set_id: str, out_dir: Path, stage_root: Path, cfg: IngestConfig, seen: dict[str, str]
) -> JournalLine:
    try:
        rgb, facts = read_photo(path, cfg)
        original = seen.get(facts.sha256) or seen.get(facts.pixel_sha256)
        if original is not None:
            raise Rejected("DUPLICATE", f"duplicate of {original} (same content)")
        seen[facts.sha256] = seen[facts.pixel_sha256] = path.name
        working, scale = downscale(rgb, cfg.max_side)
        target = _unique_name(out_dir, working_name(path.stem), ".jpg" if cfg.jpeg_quality else ".png")
        write_image(target, working, cfg.jpeg_quality)
        height, width = working.shape[:2]
        photo = facts.photo(path, target.relative_to(stage_root).as_posix(), width, height, scale)
        return JournalLine(set_id, path.name, photo=photo)
    except Rejected as rejected:
        return JournalLine(set_id, path.name, rejected=RejectedPhoto(str(path), rejected.code, rejected.reason))


def read_photo(path: Path, cfg: IngestConfig) -> tuple[Any, PhotoFacts]:
    """The photo as an upright 8-bit RGB array [H, W, 3] and what is known about it.

    Raises Rejected with one reason when the file cannot be used.
    """
    import numpy as np

    data, image, fmt = _open_image(path, cfg)
    exif = _exif(image)
    pixels, bit_depth = _decode_pixels(data, image)
    pixels = apply_orientation(pixels, exif.orientation)
    height, width = pixels.shape[:2]
    if min(height, width) < cfg.min_side:
        raise Rejected(
            "TOO_SMALL", f"{width}x{height} px is too small; the short side must be at least {cfg.min_side} px"
        )
    pixels = np.ascontiguousarray(pixels)
    pixel_hash = hashlib.sha256(f"{width}x{height}".encode() + pixels.tobytes()).hexdigest()
    return pixels, PhotoFacts(fmt, bit_depth, width, height, exif, hashlib.sha256(data).hexdigest(), pixel_hash)


def _open_image(path: Path, cfg: IngestConfig) -> tuple[bytes, Any, str]:
    """(the file's bytes, the decoded Pillow image, its format name); Rejected with one
    reason when it cannot be read or decoded, or is too large to decode."""
    from PIL import Image

    fmt, width, height = _identify(path)
    megapixels = width * height / 1e6
    if megapixels > cfg.max_megapixels:
        raise Rejected(
            "TOO_LARGE",
            f"{width}x{height} px ({megapixels:.0f} MP) is more than ingest.max-megapixels "
            f"({cfg.max_megapixels:g} MP); downscale it, or raise --ingest.max-megapixels if the "
            "machine has the memory (about 10 bytes a pixel)",
        )
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise Rejected("UNREADABLE", f"cannot be read ({exc.strerror})") from None
    if not data:
        raise Rejected("EMPTY", "the file is empty (0 bytes)")
    try:
        image = Image.open(io.BytesIO(data))
        image.load()
    except OSError as exc:
        text = str(exc)
        if "truncated" in text or "broken" in text or "EOF" in text:
            raise Rejected("TRUNCATED", "the file is truncated (the download or copy was cut short)") from None
        raise Rejected("UNREADABLE", f"the image data is corrupt ({text})") from None
    except Exception as exc:
        raise Rejected("UNREADABLE", f"the image data is corrupt ({exc})") from None
    return data, image, fmt


def _identify(path: Path) -> tuple[str, int, int]:
    """(format, width, height) from the file's header alone; Rejected when it is no photo."""
    import warnings

    from PIL import Image, UnidentifiedImageError

    try:
        size = path.stat().st_size
    except OSError as exc:
        raise Rejected("UNREADABLE", f"cannot be read ({exc.strerror})") from None
    if size == 0:
        raise Rejected("EMPTY", "the file is empty (0 bytes)")
    Image.MAX_IMAGE_PIXELS = None  # ingest.max-megapixels decides, before any decoding
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as probe:  # reads the header only
                fmt_name, (width, height) = probe.format or "", probe.size
    except UnidentifiedImageError:
        raise Rejected("NOT_IMAGE", "not an image: the content is not JPEG, PNG or TIFF") from None
    except OSError as exc:
        raise Rejected("UNREADABLE", f"cannot be read ({exc.strerror or exc})") from None
    except Exception as exc:  # Pillow raises many kinds for broken headers
        raise Rejected("UNREADABLE", f"the image header is broken ({exc})") from None
    fmt = SUPPORTED_FORMATS.get(fmt_name)
    if fmt is None:
        raise Rejected("NOT_IMAGE", f"{fmt_name} images are not supported; use JPEG, PNG or TIFF")
    if size > _MAX_FILE_BYTES:
        raise Rejected(
            "TOO_LARGE",
            f"the file is {size / 2**30:.1f} GiB; photos of more than "
            f"{_MAX_FILE_BYTES / 2**30:.0f} GiB are not read (export it as JPEG or a smaller TIFF)",
        )
    return fmt, width, height


def _exif(image: Any) -> Exif:
    try:
        exif = image.getexif()
        sub = exif.get_ifd(_EXIF_IFD)
    except Exception:
        exif, sub = {}, {}

    def number(value: Any) -> float | None:
        try:
            result = float(value)
        except (TypeError, ValueError, ZeroDivisionError):
            return None
        return result if result > 0 else None

    def text(value: Any) -> str:
        if isinstance(value, bytes):
            value = value.decode("utf-8", "replace")
        return str(value).strip("\x00 ").strip() if value is not None else ""

    orientation = exif.get(_ORIENTATION, 1)
    if not isinstance(orientation, int) or not 1 <= orientation <= 8:
        orientation = 1
    return Exif(
        orientation,
        number(sub.get(_FOCAL_LENGTH)),
        number(sub.get(_FOCAL_35MM)),
        text(exif.get(_MAKE)),
        text(exif.get(_MODEL)),
    )


def _decode_pixels(data: bytes, image: Any) -> tuple[Any, int]:
    """RGB uint8 [H, W, 3] in stored (not yet EXIF-rotated) orientation, and bit depth."""
    import cv2
    import numpy as np

    array = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if array is None:  # a TIFF variant OpenCV lacks: Pillow already decoded it
        array = np.asarray(image.convert("RGB"))
        return array, 8
    if array.ndim == 3 and array.shape[2] == 4:
        array = cv2.cvtColor(array, cv2.COLOR_BGRA2RGB)
    elif array.ndim == 3 and array.shape[2] == 3:
        array = cv2.cvtColor(array, cv2.COLOR_BGR2RGB)
    elif array.ndim == 3 and array.shape[2] == 2:  # grey + alpha
        array = array[:, :, 0]
    if array.ndim == 2:
        array = np.repeat(array[:, :, None], 3, axis=2)
    if array.dtype == np.uint16:
        return ((array.astype(np.float32) / 257.0) + 0.5).astype(np.uint8), 16
    if array.dtype == np.uint8:
        return array, 8
    if array.dtype in (np.float32, np.float64):
        return (np.clip(array, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8), 32
    raise Rejected("UNREADABLE", f"{array.dtype} pixels are not supported; save as 8 or 16 bit")


def apply_orientation(pixels: Any, orientation: int) -> Any:
    """Turn stored pixels upright according to the EXIF orientation value (1-8)."""
    import numpy as np

    if orientation == 2:
        return pixels[:, ::-1]
    if orientation == 3:
        return pixels[::-1, ::-1]
    if orientation == 4:
        return pixels[::-1, :]
    if orientation == 5:
        return np.transpose(pixels, (1, 0, 2))
    if orientation == 6:
        return np.rot90(pixels, k=-1)
    if orientation == 7:  # transverse: the mirror across the anti-diagonal
        return np.transpose(pixels[::-1, ::-1], (1, 0, 2))
    if orientation == 8:
        return np.rot90(pixels, k=1)
    return pixels


def downscale(pixels: Any, max_side: int) -> tuple[Any, float]:
    """Scale so the long side is at most ``max_side``; never upscales. Returns (image, scale)."""
    import cv2

    height, width = pixels.shape[:2]
    scale = min(1.0, max_side / max(height, width))
    if scale >= 1.0:
        return pixels, 1.0
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    return cv2.resize(pixels, size, interpolation=cv2.INTER_AREA), size[0] / width


def write_image(path: Path, rgb: Any, jpeg_quality: int) -> None:
    import cv2

    from .. import image_files

    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if jpeg_quality:
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
    else:
        params = [cv2.IMWRITE_PNG_COMPRESSION, 1]
    image_files.write_image(path, bgr, params)


def working_name(stem: str) -> str:
    """A file stem any tool takes whole: ASCII letters, digits and ``_ - .``, other runs as one ``_``
    (``IMG 0001`` -> ``IMG_0001``, ``x (2)`` -> ``x_2``, ``门楼 东`` -> ``photo``)."""
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", stem).strip("_.-")
    return safe[:80] or "photo"


def _unique_name(folder: Path, stem: str, suffix: str) -> Path:
    candidate, n = folder / f"{stem}{suffix}", 2
    while candidate.exists():
        candidate, n = folder / f"{stem}-{n}{suffix}", n + 1
    return candidate


def _manifest(job: "Job", files: dict[str, list[Path]], done: dict[tuple[str, str], JournalLine]) -> IngestRecord:
    sets = []
    for photo_set in job.spec.photo_sets:
        entries = [done[(photo_set.id, p.name)] for p in files[photo_set.id]]
        photos = tuple(e.photo for e in entries if e.photo is not None)
        rejected = tuple(e.rejected for e in entries if e.rejected is not None)
        sets.append(IngestSet(photo_set.id, photo_set.name, photo_set.path, photos, rejected))
    return IngestRecord(tuple(sets))


def _check_counts(job: "Job", manifest: IngestRecord, cfg: IngestConfig) -> None:
    for s in manifest.sets:
        if len(s.photos) >= cfg.min_photos:
            continue
        reasons: dict[str, int] = {}
        for r in s.rejected:
            reasons[r.code] = reasons.get(r.code, 0) + 1
        summary = ", ".join(f"{n} {code.lower().replace('_', ' ')}" for code, n in sorted(reasons.items()))
        raise EngineError(
            "TOO_FEW_IMAGES",
            f"photo set {s.name!r} ({s.source}) has {len(s.photos)} usable photo"
            f"{'' if len(s.photos) == 1 else 's'}, at least {cfg.min_photos} are needed"
            + (f"; rejected: {summary}" if summary else ""),
            "add overlapping photos of the same subject (20 or more work best), or remove this set from the job",
        )


def _warn_cross_set_duplicates(manifest: IngestRecord, progress: StageProgress) -> None:
    owner: dict[str, str] = {}
    for s in manifest.sets:
        for p in s.photos:
            if p.sha256 in owner and owner[p.sha256] != s.name:
                progress.warn(
                    "DUPLICATE_ACROSS_SETS",
                    f"{p.source} is also in photo set {owner[p.sha256]!r} (two or more such photos, placed in "
                    "both, join the sets into one frame)",
                )
            owner.setdefault(p.sha256, s.name)
