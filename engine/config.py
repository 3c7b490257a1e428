"""Configuration: one dataclass per stage, grouped by presets.

The same dataclasses are the command-line options (``--ingest.max-side 1024``), the
``config`` section of ``job.json`` and what the add-on shows. Each field's
``metadata["help"]`` is its documentation and its command-line help. A preset is a
set of overrides over the defaults; a job stores its preset name and any further
overrides, and the effective configuration is always recomputed from those, so that
a rerun with the same inputs gets the same configuration.
"""

import argparse
import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

from .core import names
from .core.names import parse_typed_scale
from .errors import EngineError
from .sfm.control import ControlFileError, ControlPoints, read_control_points

# The options that take one of a few words: the type is the list of them (--help, checks and the
# add-on's menus read it from here).
CameraModel = Literal["SIMPLE_RADIAL", "RADIAL", "OPENCV"]
ShareIntrinsics = Literal["auto", "yes", "no"]
FieldKind = Literal["grid", "frequency"]
Optimizer = Literal["adam", "adamw"]
Sampler = Literal["proposal", "occupancy"]
SurfaceMethod = Literal["mvs", "fusion", "density"]
LabelSource = Literal["both", "photos", "field"]
Labelling = Literal["graphcut", "diffuse"]
Matching = Literal["auto", "exhaustive", "sequential", "retrieval"]


def _opt(
    default: Any,
    doc: str,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    odd: bool = False,
    added: bool = False,
) -> Any:
    """A configuration field: its default, its help and, for a number, its range (``lo`` to
    ``hi``, above ``lo`` with ``lo_open``; odd with ``odd``; a float is always finite). A
    word option's values are its ``Literal`` type (:func:`choices_of`). Checked when a job is
    built, from the command line, job.json and the panel alike, so a wrong value is the same
    clear error before any stage runs; ``--help`` shows the values. An option ``added`` to a stage
    that finished jobs have run is left out of the stage's fingerprint while it has its default,
    so those jobs keep their stages."""
    metadata: dict[str, Any] = {"help": doc}
    if lo is not None or hi is not None:
        metadata["range"] = (lo, hi, lo_open)
    if odd:
        metadata["odd"] = True
    if added:
        metadata["added"] = True
    return field(default=default, metadata=metadata)


def describe_range(spec: dataclasses.Field) -> str:
    """The values a numeric option (each number of a list option) takes, as --help and the errors
    write them."""
    lo, hi, lo_open = spec.metadata.get("range", (None, None, False))
    parts = []
    if lo is not None and hi is not None:
        parts.append(f"more than {_num(lo)} up to {_num(hi)}" if lo_open else f"{_num(lo)} to {_num(hi)}")
    elif lo is not None:
        parts.append(f"more than {_num(lo)}" if lo_open else f"at least {_num(lo)}")
    elif hi is not None:
        parts.append(f"at most {_num(hi)}")
    if spec.metadata.get("odd"):
        parts.append("odd")
    described = ", ".join(parts)
    return f"each {described}" if described and get_origin(_field_type(spec)) is tuple else described


def _num(value: float) -> str:
    return str(value) if isinstance(value, int) else f"{value:g}"


def _check_range(name: str, spec: dataclasses.Field, value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        raise EngineError(
            "JOB_INVALID",
            f"option {name} must be a finite number, got {value!r}",
            f"{name}: {describe_range(spec) or 'a number'}",
        )
    lo, hi, lo_open = spec.metadata.get("range", (None, None, False))
    below = lo is not None and (value <= lo if lo_open else value < lo)
    above = hi is not None and value > hi
    even = spec.metadata.get("odd") and value % 2 == 0
    if below or above or even:
        raise EngineError(
            "JOB_INVALID",
            f"option {name} must be {describe_range(spec)}, got {value!r}",
            f"{name}: {spec.metadata['help']}",
        )
    return value


@dataclass
class IngestConfig:
    """Reading and normalising the photos of every photo set."""

    max_side: int = _opt(1600, "long side of the working images in pixels (never upscaled)", lo=256, hi=20000)
    min_side: int = _opt(256, "photos whose short side is below this many pixels are rejected", lo=16, hi=10000)
    min_photos: int = _opt(3, "a photo set needs at least this many usable photos", lo=2, hi=100000)
    jpeg_quality: int = _opt(
        0, "0 stores working images as lossless PNG; 1-100 stores JPEG of that quality", lo=0, hi=100
    )
    max_megapixels: float = _opt(
        250.0,
        "photos of more pixels than this many million are refused before they are "
        "decoded (decoding takes about 10 bytes a pixel)",
        lo=0,
        hi=2000,
        lo_open=True,
    )


@dataclass
class SfmConfig:
    """Structure-from-motion: cameras and sparse points of every photo set (pycolmap)."""

    max_features: int = _opt(8192, "SIFT features kept per image", lo=256, hi=1000000)
    first_octave: int = _opt(
        0,
        "SIFT's first octave: 0 starts at the working size (fast), -1 upsamples it first (finer, ~4x slower)",
        lo=-1,
        hi=3,
    )
    upsample_below_px: int = _opt(
        1000,
        "photos whose long side is below this many pixels always start SIFT from the upsampled octave",
        lo=0,
        hi=100000,
    )
    camera_model: CameraModel = _opt(
        "SIMPLE_RADIAL",
        "COLMAP camera model: SIMPLE_RADIAL, RADIAL or OPENCV",
    )
    share_intrinsics: ShareIntrinsics = _opt(
        "auto",
        "one camera for the whole set: auto (when every photo has the same size and camera), yes, no",
    )
    matching: Matching = _opt(
        "auto",
        "photo pairs to match: auto (every pair up to exhaustive-max-images photos, retrieval beyond), "
        "exhaustive, sequential (names in the order taken) or retrieval (each photo's most similar photos)",
        added=True,
    )
    exhaustive_max_images: int = _opt(
        50,
        "matching auto: match every pair of photos up to this many photos; beyond, retrieval",
        lo=2,
        hi=100000,
    )
    sequential_overlap: int = _opt(
        15, "sequential matching: each photo is matched with this many successors", lo=1, hi=1000
    )
    retrieval_neighbours: int = _opt(
        12,
        "retrieval matching: each photo is matched with this many of its most similar photos "
        "(by visual words of its SIFT features)",
        lo=1,
        hi=1000,
        added=True,
    )
    retrieval_sequential: int = _opt(
        3, "retrieval matching: and with this many photos that follow it by name", lo=0, hi=1000, added=True
    )
    min_registered_fraction: float = _opt(
        0.5, "fail if fewer than this share of a set's photos register", lo=0, hi=1, lo_open=True
    )
    marker_dictionary: str = _opt("DICT_4X4_50", "ArUco dictionary of the scale markers (OpenCV name)")
    marker_size_m: float = _opt(0.0, "side length of the ArUco markers in metres; 0: no markers", lo=0, hi=100)
    marker_min_px: float = _opt(
        20.0,
        "marker sightings whose shortest edge is below this many pixels are not used (too coarse to measure)",
        lo=1,
        hi=10000,
    )
    scale_bar_ids: tuple[int, ...] = _opt(
        (), "two marker ids at a known distance, e.g. 0,1; none: no scale bar", lo=0, hi=999
    )
    scale_bar_m: float = _opt(
        0.0, "distance between the centres of the two scale-bar markers in metres", lo=0, hi=10000
    )
    control_points: str = _opt(
        "",
        "CSV of survey control points (ArUco marker number, x, y, z in metres with z up, optionally "
        "'check' for a held-out point); the sets that see them are placed in those coordinates; empty: none",
        added=True,
    )
    control_crs: str = _opt(
        "",
        "the control points' coordinate system, recorded in the package (e.g. EPSG:25833); empty: a local grid",
        added=True,
    )
    control_tolerance_m: float = _opt(
        0.02,
        "a control point further than this many metres from where the others put it is left out of the fit",
        lo=0,
        hi=1000,
        lo_open=True,
        added=True,
    )
    join_min_markers: int = _opt(
        3,
        "sets that see this many of the same ArUco markers, or share two or more photos, come out in one "
        "frame (the first set's, or the survey's); 0: every set in its own frame",
        lo=0,
        hi=1000,
        added=True,
    )
    seed: int = _opt(0, "random seed of the mapper, for repeatable results", lo=0, hi=2147483647)

    def control(self) -> ControlPoints | None:
        """The control points of ``control_points`` (None when there are none), or JOB_INVALID naming
        the file and the line that is wrong."""
        if not self.control_points:
            return None
        try:
            return read_control_points(Path(self.control_points).expanduser())
        except ControlFileError as exc:
            raise EngineError(
                "JOB_INVALID",
                str(exc),
                "--sfm.control-points takes a CSV with one point per line: marker number, x, y, z "
                "(metres, z up) and optionally 'check', e.g. '12,500123.412,5600411.087,231.204'",
            ) from None

    def check(self) -> None:
        """Refuse a scale bar that is not two marker ids and a positive distance, and a control-point
        file that does not read, before any work."""
        self.control()
        ids = self.scale_bar_ids
        if ids and (len(ids) != 2 or ids[0] == ids[1] or self.scale_bar_m <= 0):
            raise EngineError(
                "JOB_INVALID",
                f"the scale bar {','.join(map(str, ids))} / {self.scale_bar_m} m is not "
                "two different marker ids and a positive distance",
                "e.g. --sfm.scale-bar-ids 0,1 --sfm.scale-bar-m 0.5",
            )


@dataclass
class IpsaConfig:
    """IPSA segmentation of every photo: element and damage probabilities, adapted to a
    set's own label masks when it has some."""

    weights: str = _opt("", "IPSA weights file; empty: the weights shipped in engine/weights/ipsa.pt")
    input_side: int = _opt(
        512,
        "photos are segmented at this long side in pixels (the weights were trained on photos of 224-512 px)",
        lo=64,
        hi=4096,
    )
    output_side: int = _opt(320, "long side in pixels of the stored probability maps and label masks", lo=16, hi=4096)
    min_confidence: float = _opt(
        0.5, "pixels whose top class has less probability than this are left unlabelled for the field", lo=0, hi=1
    )
    adapt_steps: int = _opt(150, "fine-tuning steps on a set's own label masks (0: never adapt)", lo=0, hi=1000000)
    adapt_lr: float = _opt(5e-4, "learning rate of the fine-tuning", lo=0, hi=1, lo_open=True)
    adapt_batch: int = _opt(4, "crops per fine-tuning step", lo=1, hi=1024)
    adapt_crop: int = _opt(256, "side of the fine-tuning crops in pixels", lo=32, hi=4096)
    seed: int = _opt(0, "random seed of the fine-tuning crops", lo=0, hi=2147483647)


@dataclass
class DepthConfig:
    """Dense multi-view stereo: a depth, normal and confidence map per photo (PatchMatch with
    slanted planes against the photo's best neighbours), kept where other photos agree."""

    max_side: int = _opt(384, "depth maps are estimated at this long side in pixels (never upscaled)", lo=32, hi=20000)
    neighbours: int = _opt(
        4,
        "each photo is matched against this many neighbours (best shared points and triangulation angle)",
        lo=1,
        hi=64,
    )
    window: int = _opt(7, "side of the matching window in pixels (odd)", lo=3, hi=63, odd=True)
    levels: int = _opt(2, "image pyramid levels (coarse to fine)", lo=1, hi=8)
    iterations: int = _opt(3, "PatchMatch iterations at the coarsest level", lo=1, hi=100)
    fine_iterations: int = _opt(2, "PatchMatch iterations at each finer level", lo=0, hi=100)
    best_k: int = _opt(
        2, "a depth's cost is the mean of its best this many neighbour costs (occlusion-robust)", lo=1, hi=64
    )
    min_texture: float = _opt(
        1e-5,
        "pixels whose matching window varies less than this (grey-level variance, "
        "image in [0, 1]) get no depth. Low on purpose: the consistency filter, not this, "
        "removes what flat regions mismatch (fountain-P11: 2e-4 left every brick face a hole)",
        lo=0,
        hi=1,
    )
    max_cost: float = _opt(0.5, "depths whose cost (1 - NCC) is above this are dropped", lo=0, hi=2, lo_open=True)
    min_consistent: int = _opt(2, "a depth is kept when at least this many neighbours' maps agree with it", lo=0, hi=64)
    max_reprojection_px: float = _opt(
        1.0,
        "agreement: the round trip through a neighbour's map lands within this many pixels",
        lo=0,
        hi=100,
        lo_open=True,
    )
    max_relative_depth: float = _opt(0.01, "agreement: and within this share of the depth", lo=0, hi=1, lo_open=True)
    seed: int = _opt(0, "random seed of the PatchMatch initialisation", lo=0, hi=2147483647)
    refine_iterations: int = _opt(
        3,
        "iterations of the second PatchMatch pass, which moves only the pixels the filter left without "
        "depth, drawn towards the planes their reliable surroundings span and towards the neighbours' "
        "maps (ACMP / ACMM; 0: no second pass)",
        lo=0,
        hi=100,
    )
    prior_weight: float = _opt(
        0.3,
        "second pass: what a plane far from its planar prior costs, in units of 1 - NCC (0: no prior)",
        lo=0,
        hi=10,
    )
    geometric_weight: float = _opt(
        0.2,
        "second pass: what a pixel of round-trip error through a neighbour's map costs, up to 3 pixels "
        "(0: photo-consistency and prior alone)",
        lo=0,
        hi=10,
    )

    def check(self) -> None:
        """Refuse a cost or an agreement that counts more neighbours than each photo is matched
        against: the maps would silently use all of them (no occlusion robustness, a weaker filter)."""
        for option, value in (("best-k", self.best_k), ("min-consistent", self.min_consistent)):
            if value > self.neighbours:
                raise EngineError(
                    "JOB_INVALID",
                    f"depth.{option} ({value}) is more than depth.neighbours ({self.neighbours}), "
                    "the photos each photo is matched against",
                    f"raise --depth.neighbours to at least {value}, or lower --depth.{option}",
                )


@dataclass
class FieldConfig:
    """The INeRF field: a radiance field with a semantic head, trained per photo set."""

    kind: FieldKind = _opt(
        "grid",
        "field: grid (multiresolution grid, fast) or frequency (the paper's vanilla NeRF MLP)",
    )
    steps: int = _opt(1000, "training steps", lo=1, hi=10000000)
    batch_rays: int = _opt(2048, "rays per step, drawn at random from every training photo", lo=64, hi=4194304)
    lr: float = _opt(1e-2, "peak learning rate (5e-4 suits the frequency field)", lo=0, hi=10, lo_open=True)
    lr_final_ratio: float = _opt(
        0.03, "the learning rate decays exponentially to this share of the peak", lo=0, hi=1, lo_open=True
    )
    optimizer: Optimizer = _opt("adam", "adam or adamw")
    weight_decay: float = _opt(1e-6, "weight decay of the MLPs (not of the grid)", lo=0, hi=1)
    levels: int = _opt(4, "grid field: resolution levels", lo=1, hi=16)
    channels: int = _opt(4, "grid field: features per level", lo=1, hi=16)
    finest_resolution: int = _opt(128, "grid field: cells along each axis of the finest level", lo=4, hi=8192)
    hidden: int = _opt(64, "grid field: width of the small MLPs", lo=8, hi=1024)
    sampler: Sampler = _opt(
        "proposal",
        "proposal: the scene contracted around the region the depth maps measured, "
        "a proposal density placing a few field samples per ray (mip-NeRF 360); occupancy: the "
        "unit box with an occupancy grid and coarse-to-fine samples (the paper's NeRF)",
    )
    samples: int = _opt(12, "proposal sampler: field samples per ray", lo=2, hi=1024)
    proposal_samples: tuple[int, ...] = _opt(
        (64, 32), "proposal sampler: proposal bins per ray, per round (comma-separated)", lo=2, hi=4096
    )
    interlevel_weight: float = _opt(
        1.0, "proposal sampler: weight of the proposal loss (mip-NeRF 360 Eq. 13)", lo=0, hi=100
    )
    depth_weight: float = _opt(
        0.1, "proposal sampler: weight of the depth supervision from the depth stage's maps (0: none)", lo=0, hi=100
    )
    depth_final_ratio: float = _opt(
        0.3, "the depth weight decays exponentially to this share of it over the run", lo=0, hi=1
    )
    depth_margin: float = _opt(
        0.005,
        "depth supervision: weight more than this share of the measured depth before "
        "the surface counts as fog; the expected depth's Huber width; depth-guided samples "
        "go half of it either side of the measured depth",
        lo=0,
        hi=1,
    )
    depth_guided: bool = _opt(
        True,
        "proposal sampler, training: the field is also sampled on each ray's measured "
        "depth and half the depth margin either side (3 more samples on measured rays)",
    )
    n_coarse: int = _opt(32, "occupancy sampler: stratified samples per ray (coarse pass)", lo=2, hi=1024)
    n_fine: int = _opt(
        32, "occupancy sampler: importance samples per ray placed from the coarse weights (fine pass)", lo=0, hi=1024
    )
    occupancy_resolution: int = _opt(
        64, "occupancy sampler: cells along each axis of the occupancy grid; 0 turns skipping off", lo=0, hi=1024
    )
    occupancy_every: int = _opt(
        16, "occupancy sampler: refresh the occupancy grid from the field every this many steps", lo=1, hi=1000000
    )
    occupancy_warmup: int = _opt(48, "occupancy sampler: steps before the first refresh", lo=0, hi=10000000)
    s3im_weight: float = _opt(
        0.1,
        "weight eta of the S3IM loss (paper Eq. 7; the S3IM paper uses 1.0); 0 turns it off",
        lo=0,
        hi=100,
    )
    s3im_kernel: int = _opt(4, "S3IM: SSIM window size", lo=1, hi=64)
    s3im_stride: int = _opt(4, "S3IM: SSIM window stride", lo=1, hi=64)
    s3im_repeats: int = _opt(
        10, "S3IM: virtual patches per step (the first in batch order, then permutations)", lo=1, hi=100
    )
    s3im_patch_height: int = _opt(64, "S3IM: rows of a virtual patch (columns: batch_rays / rows)", lo=1, hi=4096)
    distortion_weight: float = _opt(
        0.1, "weight of mip-NeRF 360's distortion loss (against fog and floaters)", lo=0, hi=100
    )
    view_degree: int = _opt(
        2,
        "grid field: spherical-harmonic bands (1-4) of the view direction its colour sees "
        "(1: colour independent of the view)",
        lo=1,
        hi=4,
    )
    semantic_weight: float = _opt(0.04, "weight of the semantic cross-entropy (Semantic-NeRF's 0.04)", lo=0, hi=100)
    soft_labels: bool = _opt(
        True,
        "without field.labels: the semantic head learns the ipsa stage's stored "
        "probabilities (soft targets) rather than its label masks",
    )
    labels: str = _opt(
        "",
        "folder of label masks <photo>_element.png / <photo>_damage.png (taxonomy ids), "
        "or with one subfolder per photo set; empty: the ipsa stage's predictions",
    )
    eval_every: int = _opt(8, "hold out one photo in this many for evaluation (0: train on all)", lo=0, hi=1000000)
    eval_scale: float = _opt(
        0.5, "held-out photos are rendered at this share of their size for PSNR/SSIM", lo=0, hi=1, lo_open=True
    )
    checkpoint_every: int = _opt(
        200, "save a checkpoint every this many steps (a cancel always saves one)", lo=1, hi=10000000
    )
    mixed_precision: bool = _opt(True, "bfloat16 autocast on CUDA GPUs that support it")
    seed: int = _opt(0, "random seed", lo=0, hi=2147483647)

    def check(self) -> None:
        if self.sampler == "proposal" and self.kind != "grid":
            raise EngineError(
                "JOB_INVALID",
                f"field.sampler proposal needs field.kind grid, not {self.kind!r}",
                "use --field.sampler occupancy with --field.kind frequency",
            )
        counts = self.proposal_samples
        if self.sampler == "proposal" and (not counts or min(counts) < 2 or self.samples < 2):
            raise EngineError(
                "JOB_INVALID",
                f"field.proposal_samples {','.join(map(str, counts))} and field.samples "
                f"{self.samples} must be counts of at least 2",
                "e.g. --field.proposal-samples 64 --field.samples 12",
            )
        if self.eval_every == 1:
            raise EngineError(
                "JOB_INVALID",
                "field.eval_every 1 would hold every photo out of training",
                "0 trains on every photo; 2 or more holds out one photo in that many",
            )
        if not 1 <= self.view_degree <= 4:
            raise EngineError(
                "JOB_INVALID",
                f"field.view_degree {self.view_degree} is not a number of spherical-harmonic bands from 1 to 4",
                "e.g. --field.view-degree 2",
            )
        if self.s3im_weight > 0 and self.batch_rays % self.s3im_patch_height:
            raise EngineError(
                "JOB_INVALID",
                f"field.batch_rays ({self.batch_rays}) must be a multiple of "
                f"field.s3im_patch_height ({self.s3im_patch_height})",
                "S3IM lays the batch out as patches of that many rows",
            )


@dataclass
class MeshConfig:
    """The surface of every field: depth fusion, clean-up, decimation, per-face labels, objects."""

    method: SurfaceMethod = _opt(
        "mvs",
        "mvs (the depth stage's multi-view stereo maps fused into a distance field), "
        "fusion (the field's rendered depths fused likewise) or density (marching cubes on the "
        "field's density at density-level)",
    )
    resolution: int = _opt(192, "lattice points along each axis of the field's box for marching cubes", lo=16, hi=2048)
    fill_from_field: bool = _opt(
        True,
        "mvs: holes in the depth maps take the field's depth where the field is "
        "opaque and agrees with the view's measured pixels; those faces are marked "
        "source = field (inferred) in the package and the report",
    )
    field_min_opacity: float = _opt(0.95, "fill_from_field: the field's opacity a hole pixel needs", lo=0, hi=1)
    depth_scale: float = _opt(
        0.25, "fusion: the training photos' depths are rendered at this share of their size", lo=0, hi=1, lo_open=True
    )
    truncation: float = _opt(
        2.0, "fusion: truncation of the signed distance, in lattice cells", lo=0, hi=100, lo_open=True
    )
    band_stretch: float = _opt(
        4.0,
        "fusion: a pixel's truncation band is stretched along its ray by 1 / cos of its incidence, up to "
        "this many times, so the band is as thick across a surface seen at a grazing angle (paving) "
        "as across one seen head-on (1: the band along the ray)",
        lo=1,
        hi=100,
    )
    min_support: int = _opt(
        3,
        "fusion: a face stays when at least this many photos' depths end on it and no more "
        "see through it (floaters and fog go)",
        lo=0,
        hi=1000,
    )
    density_level: float = _opt(
        0.0, "density: the iso-level (per box length); 0: half opacity over a field cell", lo=-1000, hi=1000
    )
    min_views: int = _opt(2, "only space seen by at least this many photos is meshed", lo=1, hi=1000)
    min_component_share: float = _opt(
        0.01, "pieces smaller than this share of the largest piece's area are removed (floaters)", lo=0, hi=1
    )
    max_hole_edges: int = _opt(24, "holes bounded by at most this many edges are filled", lo=0, hi=100000)
    max_faces: int = _opt(
        30000, "decimate (quadric edge collapse) to at most this many faces per photo set", lo=100, hi=100000000
    )
    label_source: LabelSource = _opt(
        "both",
        "per-face labels from: both (the photos' IPSA maps by visibility, times the semantic field), photos, or field",
    )
    labelling: Labelling = _opt(
        "graphcut",
        "element labels chosen by: graphcut (the whole mesh at once: each face's "
        "probabilities against borders that follow the surface's creases) or diffuse (the "
        "probabilities averaged with the neighbours', smoothing rounds; the releases before)",
    )
    geometry_weight: float = _opt(
        1.0,
        "weight of what the surface's shape says (ground plane and steps, wall "
        "planes, door recesses, columns: engine/extract/cues.py) against the photos' "
        "labels (0: photos alone)",
        lo=0,
        hi=1,
    )
    ground_band: float = _opt(
        0.02, "faces within this share of the model's height of the ground plane lie on it", lo=0, hi=0.5, lo_open=True
    )
    smoothness: float = _opt(
        1.0,
        "graphcut: the price of a label border per face edge, against a face's "
        "-log probability (higher: fewer, larger elements)",
        lo=0,
        hi=100,
    )
    smoothing: int = _opt(
        4, "diffuse: rounds of label smoothing over neighbouring faces (damage: half as many)", lo=0, hi=100
    )
    teach_steps: int = _opt(
        60,
        "the mesh's labels, drawn into the training photos, fine-tune a copy of the IPSA "
        "network for this many steps (its decoder; lr, batch, crop and seed: ipsa.adapt-*), "
        "which then labels the photos again (0: never)",
        lo=0,
        hi=1000000,
    )
    teach_min_confidence: float = _opt(
        0.6,
        "teach: faces whose label has less probability than this teach nothing (the modeler's corrections always do)",
        lo=0,
        hi=1,
    )
    min_island_share: float = _opt(
        0.0005, "element label islands below this share of the mesh's area join their neighbour", lo=0, hi=1
    )
    damage_threshold: float = _opt(
        0.5, "a face is damaged when the smoothed probability of any damage reaches this", lo=0, hi=1
    )
    min_damage_share: float = _opt(0.0002, "damage regions below this share of the mesh's area are dropped", lo=0, hi=1)
    damage_checks: bool = _opt(
        True,
        "a damage region stays only where the surface supports it (engine/extract/"
        "damage.py): its colour differs from its surroundings', a crack is a line, and on "
        "carving or relief the photos are sure",
    )
    damage_min_contrast: float = _opt(
        6.0,
        "damage_checks: the Delta E (CIE76) between a damage region's mean colour and its surroundings' it needs",
        lo=0,
        hi=100,
    )
    keep_background: bool = _opt(False, "keep faces labelled background (surroundings) as objects of their own")


@dataclass
class TextureConfig:
    """UV atlases and colour baked from the photos, per object."""

    texels: int = _opt(2_000_000, "texels shared out over a photo set's objects by their area", lo=4096, hi=1000000000)
    max_size: int = _opt(1024, "largest texture side in texels", lo=16, hi=16384)
    min_size: int = _opt(64, "smallest texture side in texels", lo=4, hi=16384)
    top_views: int = _opt(3, "each texel blends its best this many photos (by angle and distance)", lo=1, hi=32)
    held_out: bool = _opt(False, "also bake from the photos the field held out for evaluation")
    exposure: bool = _opt(True, "balance the photos' exposure (a gain per photo and channel) before blending")
    label_maps: bool = _opt(True, "also write label and damage textures per object")
    padding: int = _opt(4, "colours grow this many texels past every chart's edge", lo=0, hi=64)

    def check(self) -> None:
        if self.min_size > self.max_size:
            raise EngineError(
                "JOB_INVALID",
                f"texture.min_size ({self.min_size}) is more than texture.max_size ({self.max_size})",
                "e.g. --texture.min-size 64 --texture.max-size 1024",
            )


@dataclass
class DraftsConfig:
    """Restoration drafts: the primitive each element's label implies, fitted robustly to its surface."""

    tolerance: float = _opt(
        0.005,
        "metres: a scanned point this close to its fitted primitive counts as on it "
        "(RANSAC's inlier band, and the deviation statistics' 'within' share)",
        lo=0,
        hi=10,
        lo_open=True,
    )
    tolerance_unscaled: float = _opt(
        0.002, "the same for an unscaled set, as a share of the set's bounding-box diagonal", lo=0, hi=1, lo_open=True
    )


@dataclass
class ExportConfig:
    """The result package: .glb objects, textures, manifest and condition report."""

    upright: bool = _opt(
        True,
        "turn the model so the photos' mean up direction is +Z and its lowest point z = 0 "
        "(SfM frames have no up of their own)",
    )
    damage_offset: float = _opt(
        0.0005,
        "damage objects sit this share of the model's size off the surface (no z-fighting in renders)",
        lo=0,
        hi=0.1,
    )
    typed_scale: tuple[tuple[str, float], ...] = _opt(
        (),
        "metres per model unit of unscaled photo sets, from a distance the user typed "
        "(the add-on's Scale from Distance): 'SET=FACTOR' pairs, comma-separated; sets scaled "
        "by markers keep their scale",
    )
    photo_side: int = _opt(
        2048,
        "the package carries each camera's undistorted photo (the add-on's camera "
        "backgrounds) at most this many pixels on its long side; 0: no photos",
        lo=0,
        hi=16384,
    )

    def scale_of(self, set_id: str) -> float | None:
        """The typed metres per unit of one set, or None when none was typed for it."""
        return dict(self.typed_scale).get(set_id)


@dataclass
class JobConfig:
    """Every stage's configuration; one attribute per stage, named like the stage."""

    ingest: IngestConfig = field(default_factory=IngestConfig)
    sfm: SfmConfig = field(default_factory=SfmConfig)
    ipsa: IpsaConfig = field(default_factory=IpsaConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    field: FieldConfig = field(default_factory=FieldConfig)
    mesh: MeshConfig = dataclasses.field(default_factory=MeshConfig)  # `field` is taken above
    texture: TextureConfig = dataclasses.field(default_factory=TextureConfig)  # `field` is taken above
    drafts: DraftsConfig = dataclasses.field(default_factory=DraftsConfig)  # `field` is taken above
    export: ExportConfig = dataclasses.field(default_factory=ExportConfig)  # `field` is taken above


# Overrides per preset, as {stage: {field: value}} over the dataclass defaults.
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    # A laptop CPU: small working images, minutes not hours. The surface, the labels and the
    # textures come from the photos (multi-view stereo, IPSA, baking); the field fills the
    # maps' holes. 600 steps of the guided field: 173 s of training on the demo's bracket set,
    # held-out 23.8 dB (300 steps: 86 s, 21.7 dB; the occupancy field's 300 steps took 242 s
    # for 23.3 dB).
    "draft": {"ingest": {"max_side": 1024}, "sfm": {"max_features": 4096}, "field": {"steps": 600, "batch_rays": 2048}},
    "standard": {
        "ingest": {"max_side": 1600},
        "sfm": {"max_features": 8192},
        "field": {
            "steps": 5000,
            "batch_rays": 4096,
            "levels": 6,
            "finest_resolution": 256,
            "samples": 16,
            "proposal_samples": (96,),
            "n_coarse": 48,
            "n_fine": 48,
        },
        "depth": {"max_side": 800, "neighbours": 5, "window": 9, "levels": 3, "iterations": 4},
        "mesh": {"resolution": 320, "depth_scale": 0.5, "max_faces": 150000},
        "texture": {"texels": 8_000_000, "max_size": 2048},
    },
    # A GPU machine: full detail.
    "high": {
        "ingest": {"max_side": 3200},
        "sfm": {"max_features": 16384, "first_octave": -1},
        "field": {
            "steps": 20000,
            "batch_rays": 8192,
            "levels": 8,
            "channels": 2,
            "finest_resolution": 512,
            "samples": 24,
            "proposal_samples": (128, 64),
            "n_coarse": 64,
            "n_fine": 64,
            "occupancy_resolution": 128,
        },
        "depth": {"max_side": 1600, "neighbours": 6, "window": 11, "levels": 3, "iterations": 4, "best_k": 3},
        "mesh": {"resolution": 512, "depth_scale": 1.0, "max_faces": 500000},
        "texture": {"texels": 32_000_000, "max_size": 4096},
    },
}
DEFAULT_PRESET = names.DEFAULT_PRESET
DEVICES = tuple(name for name, _, _ in names.DEVICES)
assert tuple(PRESETS) == tuple(name for name, _, _ in names.PRESETS), "engine/core/names.py lists the presets"


def stage_sections() -> dict[str, type]:
    """{stage name: its config dataclass} in pipeline order."""
    return {f.name: f.type for f in dataclasses.fields(JobConfig)}  # type: ignore[misc]


def build_config(preset: str, overrides: dict[str, dict[str, Any]] | None = None) -> JobConfig:
    """The effective configuration of ``preset`` with ``overrides`` applied on top."""
    if preset not in PRESETS:
        raise EngineError(
            "JOB_INVALID",
            f"unknown preset {preset!r}",
            f"choose one of {', '.join(PRESETS)}",
        )
    config = JobConfig()
    for source in (PRESETS[preset], overrides or {}):
        _apply(config, source)
    for stage in stage_sections():
        check = getattr(getattr(config, stage), "check", None)
        if check is not None:
            check()
    return config


def config_to_dict(config: JobConfig) -> dict[str, dict[str, Any]]:
    return dataclasses.asdict(config)


def section_fingerprint_values(section: Any) -> dict[str, Any]:
    """A stage's options as its fingerprint describes them: a list or pairs option as the command line
    writes it ("64,32", "east=0.5"; "" for none), as it was stored when such options were strings, so a
    job made then does not redo its stages for the change of type."""
    values = dataclasses.asdict(section)
    for spec in dataclasses.fields(section):
        if spec.metadata.get("added") and values[spec.name] == spec.default:
            del values[spec.name]  # an option added since jobs were made, at its default: as before it was
    return {name: command_line_text(value) if isinstance(value, tuple) else value for name, value in values.items()}


def _apply(config: JobConfig, overrides: dict[str, dict[str, Any]]) -> None:
    sections = stage_sections()
    for stage, values in overrides.items():
        if stage not in sections or not isinstance(values, dict):
            raise EngineError(
                "JOB_INVALID",
                f"configuration names an unknown stage {stage!r}",
                f"stages with options: {', '.join(sections)}",
            )
        section = getattr(config, stage)
        known = {f.name: f for f in dataclasses.fields(section)}
        for name, value in values.items():
            if name not in known:
                raise EngineError(
                    "JOB_INVALID",
                    f"unknown option {stage}.{name}",
                    f"{stage} options: {', '.join(known)}",
                )
            setattr(section, name, _coerce(f"{stage}.{name.replace('_', '-')}", known[name], value))


def choices_of(spec: dataclasses.Field) -> tuple[str, ...] | None:
    """The words a ``Literal`` option takes, in order (None for any other option)."""
    kind = _field_type(spec)
    return tuple(get_args(kind)) if get_origin(kind) is Literal else None


def _coerce(name: str, spec: dataclasses.Field, value: Any) -> Any:
    kind = _field_type(spec)
    choices = choices_of(spec)
    if choices is not None:
        if isinstance(value, str) and value in choices:
            return value
        raise EngineError(
            "JOB_INVALID", f"option {name} must be one of {', '.join(choices)}, got {value!r}", spec.metadata["help"]
        )
    if _is_pairs(kind):
        return _coerce_pairs(name, spec, value)
    if get_origin(kind) is tuple:
        return _coerce_list(name, spec, value)
    if kind is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("1", "true", "yes", "on", "0", "false", "no", "off"):
            return value.lower() in ("1", "true", "yes", "on")
    elif kind in (int, float, str):
        try:
            if isinstance(value, bool) and kind is not str:
                raise TypeError  # True is not a count
            if kind is int and isinstance(value, float) and not value.is_integer():
                raise ValueError
            coerced = kind(value)
        except (TypeError, ValueError, OverflowError):
            pass
        else:
            return coerced if kind is str else _check_range(name, spec, coerced)
    else:
        return value
    raise EngineError("JOB_INVALID", f"option {name} must be {kind.__name__}, got {value!r}", spec.metadata["help"])


def _coerce_list(name: str, spec: dataclasses.Field, value: Any) -> tuple[int, ...]:
    """A list option (``tuple[int, ...]``) from a list, or from the command line's comma-separated
    words ("64,32"; "" is none); each number in the option's range."""
    words = value.replace(" ", "").split(",") if isinstance(value, str) else value
    try:
        if not isinstance(words, (list, tuple)) or any(isinstance(w, (bool, float)) for w in words):
            raise TypeError
        numbers = tuple(int(w) for w in words if w != "")
    except (TypeError, ValueError):
        raise EngineError(
            "JOB_INVALID",
            f"option {name} must be whole numbers separated by commas, got {value!r}",
            f"{name}: {spec.metadata['help']}",
        ) from None
    for number in numbers:
        _check_range(name, spec, number)
    return numbers


def _is_pairs(kind: Any) -> bool:
    """A pairs option: ``tuple[tuple[str, float], ...]`` (set name, number), like ``export.typed-scale``."""
    return get_origin(kind) is tuple and get_origin(get_args(kind)[0]) is tuple


def _coerce_pairs(name: str, spec: dataclasses.Field, value: Any) -> tuple[tuple[str, float], ...]:
    """A pairs option from the command line's "SET=FACTOR,SET=FACTOR" (what the add-on passes; ""
    is none), or from job.json's [[set, factor], ...]; each factor a positive finite number, the
    last of a set's pairs wins, sorted by set so the same scales always read the same."""
    pairs = parse_typed_scale(value) if isinstance(value, str) else _pairs_of_list(value)
    if pairs is None:
        raise EngineError(
            "JOB_INVALID",
            f"option {name} must be SET=FACTOR pairs with positive factors, got {value!r}",
            f"e.g. --{name} east-wall=0.6532 (metres per unit of the set east-wall)",
        )
    return tuple(sorted(pairs.items()))


def _pairs_of_list(value: Any) -> dict[str, float] | None:
    """{set: factor} of job.json's [[set, factor], ...], or None when it is not such pairs."""
    if not isinstance(value, (list, tuple)):
        return None
    pairs: dict[str, float] = {}
    for pair in value:
        if not (isinstance(pair, (list, tuple)) and len(pair) == 2 and isinstance(pair[0], str) and pair[0].strip()):
            return None
        factor = pair[1]
        if (
            isinstance(factor, bool)
            or not isinstance(factor, (int, float))
            or not (factor > 0 and math.isfinite(factor))
        ):
            return None
        pairs[pair[0].strip()] = float(factor)
    return pairs


def command_line_text(value: Any) -> str:
    """A list or pairs option's value as the command line writes it: "64,32", "east=0.5,west=2"."""
    return ",".join(f"{item[0]}={item[1]:.9g}" if isinstance(item, tuple) else str(item) for item in value)


def _field_type(spec: dataclasses.Field) -> type:
    hints = typing.get_type_hints(type("_", (), {"__annotations__": {"x": spec.type}}))
    return hints["x"]


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--<stage>.<option>`` for every configuration field."""
    for stage, cls in stage_sections().items():
        group = parser.add_argument_group(f"{stage} options", cls.__doc__)
        for spec in dataclasses.fields(cls):
            group.add_argument(
                f"--{stage}.{spec.name.replace('_', '-')}",
                dest=f"cfg__{stage}__{spec.name}",
                metavar=_metavar(spec),
                default=None,
                help=f"{spec.metadata['help']} ({_help_values(spec)}default {_shown(spec.default)} before the preset)",
            )


def _shown(value: Any) -> str:
    """An option's value as the command line writes it."""
    if isinstance(value, tuple):
        return command_line_text(value) or "none"
    return repr(value)


def _metavar(spec: dataclasses.Field) -> str:
    kind = _field_type(spec)
    if (choices := choices_of(spec)) is not None:
        return "|".join(choices)
    if _is_pairs(kind):
        return "SET=FACTOR,..."
    return "INT,INT,..." if get_origin(kind) is tuple else kind.__name__.upper()


def _help_values(spec: dataclasses.Field) -> str:
    values = describe_range(spec)
    return f"{values}; " if values else ""


def overrides_from_args(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """The ``--<stage>.<option>`` values given on the command line, as overrides."""
    overrides: dict[str, dict[str, Any]] = {}
    for key, value in vars(args).items():
        if key.startswith("cfg__") and value is not None:
            _, stage, name = key.split("__", 2)
            overrides.setdefault(stage, {})[name] = value
    return overrides
