"""``python -m engine.bench drafts --scene DIR [--job JOB | --preset draft --work W]``: the
restoration drafts of a sample scene against what the scene was built as.

The job's package (run here as ``bench extract`` does, or an existing ``--job``) is
aligned to the ground truth by its cameras (Umeyama similarity, so lengths are metres
in the truth's frame, whose +z is true vertical). Every draft is matched to the true
primitive of the same label and kind nearest to it (``gt/elements.json``, written by
tools/samples.py), and compared:

- cylinder: radius, height (relative error), lean from the true vertical (degrees; the
  engine's own lean, against its photo-based up, is printed beside it), axis position;
- box: the three dimensions (relative error, longest first; a size with fewer than two of its
  faces seen is marked: it is the extent of what was seen);
- plane: the angle between the normals (degrees), the outline area (relative error);
- blocks (a bracket set): how many of its true untapered blocks a fitted block matches
  one to one (centre within 3 cm, axes within 10 degrees, every side along the true block's
  axes within 1.5 cm), and their side errors.

A size or area the photos cover only in part (the sample's column runs out of the bottom of
every photo) is also compared with the part that at least two photos see unoccluded (the row
"..., photographed"; ``photographed`` finds it from the true depth maps): no method can
reconstruct more than that.

The true radius is the one the scene gave Blender; its polygonal cylinder (``segments``
sides) is on average 0.3 % (32 sides) inside that circle.
Prints one table and writes JSON (``bench/out/drafts-<scene>.json``).
"""

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from ..core import package
from .engine_run import REPO, run_engine

HELP = "restoration drafts against a sample scene's primitives"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This benchmark's command-line options (``python -m engine.bench drafts --help``)."""
    parser.add_argument("--scene", required=True, help="a sample scene (tools/samples.py): images/ and gt/")
    parser.add_argument("--job", help="a finished job of that scene (default: run the engine on it)")
    parser.add_argument("--preset", default="draft", help="the engine preset to run (without --job)")
    parser.add_argument("--work", help="folder for the job (default bench/work); reused")
    parser.add_argument("--out", help="the JSON file to write (default bench/out/drafts-<scene>.json)")
    parser.add_argument(
        "--typed-distance",
        action="store_true",
        help="then scale the unscaled job from a typed distance across its largest wall and "
        "compare the report's areas (reruns drafts and export)",
    )
    parser.add_argument("engine_args", nargs="*", help="more engine options after --")


def true_elements(scene: Path) -> list[dict[str, Any]]:
    path = scene / "gt" / "elements.json"
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} is missing: render the sample again with this release's tools/samples.py "
            "(it records what every primitive was built as)"
        )
    return json.loads(path.read_text(encoding="utf-8"))["elements"]


def in_truth_frame(draft: dict[str, Any], sim: Any) -> dict[str, Any]:
    """A draft's parameters moved by the similarity ``sim`` (package frame -> truth, metres)."""
    rotation, scale = sim.rotation, sim.scale
    kind = draft["primitive"]
    if kind == "cylinder":
        axis = rotation @ np.asarray(draft["axis"])
        return {
            "center": sim.apply(np.asarray(draft["center"])[None])[0],
            "axis": axis * np.sign(axis[2] or 1.0),
            "radius": scale * draft["radius"],
            "height": scale * draft["height"],
        }
    if kind == "box":
        return {
            "center": sim.apply(np.asarray(draft["center"])[None])[0],
            "axes": np.asarray(draft["axes"]) @ rotation.T,
            "size": scale * np.asarray(draft["size"]),
        }
    area = draft.get("outline_area")
    return {
        "center": sim.apply(np.asarray(draft["origin"])[None])[0],
        "normal": rotation @ np.asarray(draft["normal"]),
        "area": None if area is None else scale**2 * area,
    }


SPACING = 0.01  # m between the surface samples of a true primitive


def surface_samples(entry: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, float]:
    """Points [N, 3] on a true primitive's surface every ``SPACING``, their coordinates [N, k] in
    the primitive's frame (cylinder: along the axis; box: along its three axes; plane: u, v),
    and the area one point stands for."""
    from ..core.primitives import across

    centre = true_center(entry)
    if entry["primitive"] == "cylinder":
        axis = np.asarray(entry["axis"], float)
        e1, e2 = across(axis)
        ring = max(16, round(2 * np.pi * entry["radius"] / SPACING))
        a, h = np.meshgrid(
            np.linspace(0, 2 * np.pi, ring, endpoint=False),
            np.arange(-entry["height"] / 2, entry["height"] / 2, SPACING) + SPACING / 2,
        )
        a, h = a.ravel(), h.ravel()
        points = centre + h[:, None] * axis + entry["radius"] * (np.cos(a)[:, None] * e1 + np.sin(a)[:, None] * e2)
        return points, h[:, None], 2 * np.pi * entry["radius"] * SPACING / ring
    if entry["primitive"] == "box":
        axes, half = np.asarray(entry["axes"], float), np.asarray(entry["size"], float) / 2
        local = []
        for k in range(3):
            i, j = [m for m in range(3) if m != k]
            gi, gj = np.meshgrid(
                np.arange(-half[i], half[i], SPACING) + SPACING / 2, np.arange(-half[j], half[j], SPACING) + SPACING / 2
            )
            for side in (-1, 1):
                face = np.zeros((gi.size, 3))
                face[:, i], face[:, j], face[:, k] = gi.ravel(), gj.ravel(), side * half[k]
                local.append(face)
        local = np.concatenate(local)
        return centre + local @ axes, local, SPACING**2
    normal = np.asarray(entry["normal"], float)
    u = np.cross([0.0, 0.0, 1.0], normal) if abs(normal[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    gu, gv = np.meshgrid(
        np.arange(-entry["width"] / 2, entry["width"] / 2, SPACING) + SPACING / 2,
        np.arange(-entry["height"] / 2, entry["height"] / 2, SPACING) + SPACING / 2,
    )
    local = np.stack([gu.ravel(), gv.ravel()], 1)
    return centre + local @ np.stack([u, v]), local, SPACING**2


def photographed(entry: dict[str, Any], truth: Any, min_views: int = 2) -> dict[str, Any]:
    """What of a true primitive the photos can measure: its surface points that at least
    ``min_views`` photos see unoccluded (the point's depth within 0.5 % of the true depth map
    there), and their extent: the height of a cylinder, the three sizes of a box (longest
    first, as the fits report them), the area of a plane. A part no two photos see cannot be
    reconstructed by any method, so a fit is compared with this as well as with the whole."""
    points, local, area = surface_samples(entry)
    views = np.zeros(len(points), int)
    for name, camera in truth.cameras.items():
        depth = truth.depth(name)
        uv, z = camera.project(points)
        u, v = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        inside = (z > 0) & (u >= 0) & (v >= 0) & (u < depth.shape[1]) & (v < depth.shape[0])
        seen = np.zeros(len(points), bool)
        d = depth[v[inside], u[inside]]
        seen[inside] = (d > 0) & (np.abs(z[inside] - d) <= np.maximum(0.005 * d, 0.003))
        views += seen
    seen = views >= min_views
    result: dict[str, Any] = {"share": float(seen.mean())}
    if not seen.any():
        return result
    if entry["primitive"] == "cylinder":
        result["height"] = float(np.ptp(local[seen, 0])) + SPACING
    elif entry["primitive"] == "box":
        order = np.argsort(entry["size"])[::-1]
        result["size"] = [min(float(entry["size"][k]), float(np.ptp(local[seen, k])) + SPACING) for k in order]
    else:
        result["area"] = float(seen.sum() * area)
    return result


def true_center(entry: dict[str, Any]) -> np.ndarray:
    return np.asarray(entry.get("center", entry.get("origin")), float)


def cylinder_rows(fitted: dict[str, Any], truth: dict[str, Any], draft: dict[str, Any], seen: dict[str, Any]) -> list:
    """A column's rows: radius, height (and the photographed part's), lean, the engine's lean, axis offset."""
    lean = float(np.degrees(np.arccos(min(1.0, abs(fitted["axis"][2])))))
    true_lean = float(np.degrees(np.arccos(min(1.0, abs(truth["axis"][2])))))
    offset = fitted["center"] - np.asarray(truth["center"])
    offset -= (offset @ np.asarray(truth["axis"])) * np.asarray(truth["axis"])
    rows = [
        ("radius m", fitted["radius"], truth["radius"], fitted["radius"] / truth["radius"] - 1, "rel"),
        ("height m", fitted["height"], truth["height"], fitted["height"] / truth["height"] - 1, "rel"),
    ]
    if seen.get("height") and seen["height"] < 0.99 * truth["height"]:
        rows.append(
            ("height m, photographed", fitted["height"], seen["height"], fitted["height"] / seen["height"] - 1, "rel")
        )
    return rows + [
        ("lean deg", lean, true_lean, lean - true_lean, "deg"),
        ("lean (engine's up) deg", draft["lean_deg"], true_lean, draft["lean_deg"] - true_lean, "deg"),
        ("axis offset m", float(np.linalg.norm(offset)), 0.0, float(np.linalg.norm(offset)), "m"),
    ]


def compare(
    label: str,
    kind: str,
    fitted: dict[str, Any],
    truth: dict[str, Any],
    draft: dict[str, Any],
    seen: dict[str, Any] | None = None,
) -> list:
    """(quantity, fitted, true, error, unit of the error) rows of one matched draft; with ``seen``
    (``photographed``), a size or area the photos cover only in part is compared with that part
    too (the row "..., photographed")."""
    seen = seen or {}
    rows = []
    if kind == "cylinder":
        rows += cylinder_rows(fitted, truth, draft, seen)
    elif kind == "box":
        true_size = sorted(truth["size"], reverse=True)
        faces_seen = draft.get("faces_seen", (2, 2, 2))
        for k, (name, got, want, faces) in enumerate(
            zip(("length", "width", "height"), fitted["size"], true_size, faces_seen)
        ):
            note = "" if faces == 2 else f" ({faces} of 2 faces seen)"
            rows.append((f"{name} m{note}", float(got), float(want), float(got) / float(want) - 1, "rel"))
            part = seen.get("size", true_size)[k]
            if part < 0.99 * want:
                rows.append((f"{name} m, photographed", float(got), part, float(got) / part - 1, "rel"))
    else:
        angle = float(np.degrees(np.arccos(min(1.0, abs(float(fitted["normal"] @ np.asarray(truth["normal"])))))))
        rows.append(("normal deg", angle, 0.0, angle, "deg"))
        if fitted["area"] is not None and "area" in truth:
            rows.append(("outline area m2", fitted["area"], truth["area"], fitted["area"] / truth["area"] - 1, "rel"))
            if seen.get("area") and seen["area"] < 0.99 * truth["area"]:
                rows.append(
                    (
                        "outline area m2, photographed",
                        fitted["area"],
                        seen["area"],
                        fitted["area"] / seen["area"] - 1,
                        "rel",
                    )
                )
    return rows


BLOCK_CENTRE_M, BLOCK_SIDE_M, BLOCK_ANGLE_DEG = 0.03, 0.015, 10.0  # a fitted block matches a true one within these


def block_sides(fitted: dict[str, Any], truth: dict[str, Any]) -> np.ndarray | None:
    """A fitted block's sides along the true block's axes, or None when its axes are more than
    ``BLOCK_ANGLE_DEG`` off them (two crossing gong share a centre and a size, so a block must be
    compared in its own orientation)."""
    true_axes, axes = np.asarray(truth["axes"], float), np.asarray(fitted["axes"], float)
    dots = np.abs(true_axes @ axes.T)  # [true axis, fitted axis]
    order = dots.argmax(1)
    if len(set(order.tolist())) < 3 or dots[np.arange(3), order].min() < np.cos(np.radians(BLOCK_ANGLE_DEG)):
        return None
    return np.asarray(fitted["size"], float)[order]


def match_blocks(fitted: list[dict[str, Any]], truths: list[dict[str, Any]]) -> list[tuple[int, int, np.ndarray]]:
    """One-to-one matches (true index, fitted index, side errors along the true axes) of fitted
    blocks with true ones: centre within ``BLOCK_CENTRE_M``, axes within ``BLOCK_ANGLE_DEG``, every
    side within ``BLOCK_SIDE_M``; the closest pairs (largest side error) are taken first."""
    pairs = []
    for t, truth in enumerate(truths):
        for f, block in enumerate(fitted):
            if np.linalg.norm(np.asarray(block["center"]) - np.asarray(truth["center"])) >= BLOCK_CENTRE_M:
                continue
            sides = block_sides(block, truth)
            if sides is not None:
                error = np.abs(sides - np.asarray(truth["size"], float))
                if error.max() <= BLOCK_SIDE_M:
                    pairs.append((float(error.max()), t, f, error))
    matches, used_t, used_f = [], set(), set()
    for _, t, f, error in sorted(pairs, key=lambda pair: pair[0]):
        if t not in used_t and f not in used_f:
            matches.append((t, f, error))
            used_t.add(t)
            used_f.add(f)
    return sorted(matches, key=lambda match: match[0])


def blocks_row(entry: dict[str, Any], draft: dict[str, Any], sim: Any, truths: list[dict[str, Any]]) -> dict:
    """A bracket set's blocks against its true (untapered) blocks: how many of them a fitted block
    matches one to one (``match_blocks``) and the side errors of those."""
    fitted = [in_truth_frame({"primitive": "box", **block}, sim) for block in draft["blocks"]]
    matches = match_blocks(fitted, truths)
    matched = len(matches)
    rows = [
        ("true blocks matched", float(matched), float(len(truths)), float(matched - len(truths)), "count"),
        ("fitted blocks", float(len(fitted)), float(len(truths)), float(len(fitted) - len(truths)), "count"),
    ]
    if matches:
        mean = float(np.mean(np.concatenate([error for _, _, error in matches])))
        rows.append(("side error of matched m", mean, 0.0, mean, "m"))
    row = {
        "object": entry["id"],
        "label": entry["label"],
        "primitive": "blocks",
        "matched": f"{len(truths)} boxes",
        "rms_mm": 1000 * sim.scale * draft["deviation"]["rms"],
        "within_share": draft["deviation"]["within_share"],
        "rows": [dict(zip(("quantity", "fitted", "true", "error", "unit"), r)) for r in rows],
    }
    row["blocks"] = [truths[t]["name"] for t, _, _ in matches]
    return row


def draft_row(entry: dict[str, Any], elements: list[dict[str, Any]], sim: Any, truth: Any) -> dict[str, Any] | None:
    """One object's draft against the nearest true element of its label and primitive (None: no draft)."""
    draft = entry.get("draft")
    if not draft or "failed" in draft:
        return None
    kind = draft["primitive"]
    if kind == "blocks":
        boxes = [e for e in elements if e["label"] == entry["label"] and e["primitive"] == "box"]
        return blocks_row(entry, draft, sim, boxes)
    fitted = in_truth_frame(draft, sim)
    candidates = [e for e in elements if e["label"] == entry["label"] and e["primitive"] == kind]
    row = {
        "object": entry["id"],
        "label": entry["label"],
        "primitive": kind,
        "matched": None,
        "rms_mm": 1000 * sim.scale * draft["deviation"]["rms"],
        "within_share": draft["deviation"]["within_share"],
        "rows": [],
    }
    if candidates:
        nearest = min(candidates, key=lambda e: float(np.linalg.norm(true_center(e) - fitted["center"])))
        compared = compare(entry["label"], kind, fitted, nearest, draft, photographed(nearest, truth))
        row.update(
            matched=nearest["name"],
            rows=[dict(zip(("quantity", "fitted", "true", "error", "unit"), r)) for r in compared],
        )
    return row


def main(args: Any) -> int:
    from ..core.package import read_manifest
    from .extract import run_engine
    from .ground_truth import align_to_truth, read_sample_truth

    scene = Path(args.scene).resolve()
    truth = read_sample_truth(scene)
    elements = true_elements(scene)
    if args.job:
        job = Path(args.job)
    else:
        work = Path(args.work) if args.work else REPO / "bench" / "work"
        job = work / f"{scene.name}-{args.preset}"
        run_engine(scene, job, args.preset, args.engine_args or [])
    manifest = read_manifest(job / "export")
    (set_entry,) = manifest["sets"]
    sim, alignment_m = align_to_truth(manifest, set_entry["id"], truth.cameras)
    table = [row for entry in manifest["objects"] if (row := draft_row(entry, elements, sim, truth)) is not None]
    print_table(scene.name, alignment_m, table)
    typed = typed_distance_check(job, manifest, sim, set_entry["id"], args.preset) if args.typed_distance else None
    out = Path(args.out) if args.out else REPO / "bench" / "out" / f"drafts-{scene.name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "scene": str(scene),
                "job": str(job),
                "alignment_m": alignment_m,
                "drafts": table,
                "typed_distance": typed,
            },
            indent=2,
            default=float,
        ),
        encoding="utf-8",
    )
    print(f"wrote {out}")
    return 0


def wall_ends(job: Path, manifest: dict[str, Any]) -> tuple[dict[str, Any], np.ndarray]:
    """The largest wall (or other outlined plane) object and two of its vertices at mid height, one at
    each end along it."""
    from ..core.gltf import read_glb

    planes = [
        o
        for o in manifest["objects"]
        if (o.get("draft") or {}).get("primitive") == "plane" and "outline_area" in o["draft"]
    ]
    wall = max(planes, key=lambda o: (o["label"] == "wall", o["draft"]["outline_area"]))
    draft = wall["draft"]
    vertices = read_glb(job / "export" / wall["glb"])["vertices"]
    uv = np.stack([(vertices - draft["origin"]) @ np.asarray(draft[k]) for k in ("u_axis", "v_axis")], axis=1)
    middle = np.abs(uv[:, 1] - np.median(uv[:, 1])) < 0.05 * np.ptp(uv[:, 1])
    return wall, vertices[middle][[int(uv[middle, 0].argmin()), int(uv[middle, 0].argmax())]]


def rerun_with_typed_scale(job: Path, preset: str, set_id: str, factor: float) -> None:
    """``python -m engine run`` on the job again with the typed metres per unit for the set."""
    run_engine(job, "--preset", preset, "--export.typed-scale", f"{set_id}={factor:.9g}", what="the typed-scale rerun")


def typed_distance_check(job: Path, manifest: dict[str, Any], sim: Any, set_id: str, preset: str) -> dict:
    """Scale from a distance as a modeler would use it on an unscaled job: two vertices at the two
    ends of the largest wall (or ground) at mid height, their true distance typed to the millimetre
    (the truth frame's distance of those two surface points), ``--export.typed-scale`` at the next
    run; then every area of the report against the same area in the truth's scale (the camera
    alignment's), and the largest plane's outline area against the scene's."""
    if manifest["units"] != "unscaled":
        raise SystemExit(
            f"--typed-distance needs an unscaled job; {job} is in {manifest['units']} (rerun it with "
            "--export.typed-scale '' first)"
        )
    wall, ends = wall_ends(job, manifest)
    typed_m = round(float(np.linalg.norm(np.diff(sim.apply(ends), axis=0))), 3)
    factor = typed_m / float(np.linalg.norm(ends[1] - ends[0]))
    before = json.loads((job / "export" / package.REPORT).read_text(encoding="utf-8"))
    rerun_with_typed_scale(job, preset, set_id, factor)
    after = json.loads((job / "export" / package.REPORT).read_text(encoding="utf-8"))
    if [a["id"] for a in before["objects"]] != [b["id"] for b in after["objects"]]:
        raise RuntimeError(
            "the typed-scale rerun changed the objects: an earlier stage was out of date; run the job to the end first"
        )
    errors = [
        b["area"] / (a["area"] * sim.scale**2) - 1 for a, b in zip(before["objects"], after["objects"]) if a["area"] > 0
    ]
    outline = next(d for d in after["drafts"] if d["object"] == wall["id"])["outline_area"]
    result = {
        "object": wall["id"],
        "typed_m": typed_m,
        "metres_per_unit": factor,
        "alignment_scale": sim.scale,
        "scale_error": factor / sim.scale - 1,
        "area_errors": errors,
        "units": after["units"],
        "outline_area_m2": outline,
    }
    print(
        f"scale from a distance: {wall['id']} end to end at mid height, typed {typed_m:.3f} m -> "
        f"{factor:.6f} m per unit (camera alignment {sim.scale:.6f}, {100 * result['scale_error']:+.3f} %); "
        f"{len(errors)} report areas off the truth's scale by {100 * min(errors):+.3f} to "
        f"{100 * max(errors):+.3f} %; "
        f"units {after['units']}; {wall['label']} outline {outline:.3f} m2"
    )
    return result


def print_table(scene: str, alignment_m: float, table: list[dict[str, Any]]) -> None:
    print(f"{scene}: package aligned to the truth by its cameras ({1000 * alignment_m:.1f} mm mean camera error)")
    print(
        f"{'object':<22} {'primitive':<9} {'true element':<16} {'quantity':<34} {'fitted':>9} {'true':>9} "
        f"{'error':>9} | {'RMS mm':>6} {'within':>6}"
    )
    for item in table:
        head = f"{item['object']:<22} {item['primitive']:<9} {str(item['matched']):<16}"
        tail = f"| {item['rms_mm']:6.1f} {100 * item.get('within_share', 0):5.0f}%"
        if not item["rows"]:
            print(f"{head} {'(no true element of this label)':<54} {tail}")
        for n, row in enumerate(item["rows"]):
            error = (
                f"{100 * row['error']:+8.2f}%"
                if row["unit"] == "rel"
                else f"{1000 * row['error']:+7.1f}mm"
                if row["unit"] == "m"
                else f"{row['error']:+9.0f}"
                if row["unit"] == "count"
                else f"{row['error']:+8.2f}d"
            )
            print(
                f"{head if n == 0 else ' ' * len(head)} {row['quantity']:<34} {row['fitted']:9.4f} "
                f"{row['true']:9.4f} {error:>9} {tail if n == 0 else ''}"
            )
        if "blocks" in item:
            print(f"{' ' * len(head)} matched: {', '.join(item['blocks']) or 'none'}")
