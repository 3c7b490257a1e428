"""Render sample photo sets from the command line, in the Blender environment:

    .venv-blender/bin/python tools/samples.py --scene bracket --photos 24 --size 400x300 --out DIR
    .venv-blender/bin/python tools/samples.py --scene wall --variants 20 --out DIR   # training variants

Scenes: bracket, wall, stele, street. See addon/samples/render.py for what is written.
"""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

if __name__ == "__main__":
    namespace: dict = {}
    exec((ROOT / "addon" / "samples" / "__init__.py").read_text(), namespace)  # LAUNCH_CODE, no bpy needed
    sys.argv = [sys.argv[0], "--", str(ROOT), *sys.argv[1:]]
    exec(namespace["LAUNCH_CODE"], {"__name__": "__yingzao_samples__"})
