"""Import benchmark: a large result package into Blender, the add-on's stepped importer
against Blender's own glTF importer (one ``import_scene.gltf`` call per object) on the
same package, in the same run.

    .venv-blender/bin/python tools/bench_import.py [--objects 200] [--subdivisions 20] [--out bench/out/import.json]

Prints a table (total time, the longest the interface is held at a time, steps) and
writes JSON. 200 objects of 4800 triangles: about a million triangles.
"""

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_session  # noqa: E402

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("--objects", type=int, default=200)
parser.add_argument("--subdivisions", type=int, default=20, help="grid per box side: 12 n^2 triangles per object")
parser.add_argument("--out", type=Path, default=blender_session.ROOT / "bench" / "out" / "import.json")
args = parser.parse_args()

work = Path(tempfile.mkdtemp(prefix="yingzao-bench-import-"))
blender_session.prepare(work / "user")
import bpy  # noqa: E402
import packages  # noqa: E402

addon = blender_session.load_addon(work / "user")
job = work / "job"
started = time.perf_counter()
manifest = packages.write_package(
    job / "export", elements=args.objects, damage_every=0, subdivisions=args.subdivisions, texture_size=64, cameras=20
)
triangles = sum(o["faces"] for o in manifest["objects"])
print(
    f"package: {len(manifest['objects'])} objects, {triangles} triangles, written in "
    f"{time.perf_counter() - started:.1f} s",
    file=sys.stderr,
)

scene = bpy.context.scene
holds = []
started = time.perf_counter()
addon.importer.start(scene, job)
while True:
    tick = time.perf_counter()
    done = addon.importer.step()
    holds.append(time.perf_counter() - tick)
    if done:
        break
steps, longest = len(holds), max(holds)
stepped = time.perf_counter() - started
job_state = addon.importer.current()
assert not job_state.failed, job_state.failed
imported = sum(o.type == "MESH" for o in scene.yingzao.imported_collection.all_objects)

baseline_holds = []
started = time.perf_counter()
for entry in manifest["objects"]:
    tick = time.perf_counter()
    bpy.ops.import_scene.gltf(filepath=str(job / "export" / entry["glb"]))
    baseline_holds.append(time.perf_counter() - tick)
baseline = time.perf_counter() - started
baseline_longest = max(baseline_holds)


def p95(values: list) -> float:
    return sorted(values)[int(0.95 * (len(values) - 1))]


rows = [
    ("yingzao importer (stepped)", stepped, longest, p95(holds), steps),
    ("glTF importer, one call per object", baseline, baseline_longest, p95(baseline_holds), len(baseline_holds)),
]
machine = f"{platform.machine()}, {__import__('os').cpu_count()} cores, Blender {bpy.app.version_string}"
print(
    f"import benchmark: {len(manifest['objects'])} objects, {triangles} triangles, {imported} mesh objects "
    f"imported; {machine}"
)
print(f"{'importer':38s} {'total s':>8s} {'longest hold ms':>16s} {'p95 hold ms':>12s} {'steps':>6s}")
for name, total, hold, typical, count in rows:
    print(f"{name:38s} {total:8.2f} {1000 * hold:16.1f} {1000 * typical:12.1f} {count:6d}")
print(f"baseline / yingzao total time: {baseline / stepped:.1f}x; longest hold: {baseline_longest / longest:.1f}x")
args.out.parent.mkdir(parents=True, exist_ok=True)
args.out.write_text(
    json.dumps(
        {
            "machine": machine,
            "objects": len(manifest["objects"]),
            "triangles": triangles,
            "yingzao": {
                "seconds": round(stepped, 3),
                "longest_hold_ms": round(1000 * longest, 2),
                "p95_hold_ms": round(1000 * p95(holds), 2),
                "steps": steps,
            },
            "gltf_baseline": {
                "seconds": round(baseline, 3),
                "longest_hold_ms": round(1000 * baseline_longest, 2),
                "p95_hold_ms": round(1000 * p95(baseline_holds), 2),
            },
        },
        indent=2,
    )
)
print(f"wrote {args.out}")
