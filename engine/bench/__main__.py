"""``python -m engine.bench <benchmark> ...``: print a table, write JSON."""

import argparse
import sys

from . import sfm


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m engine.bench", description=__doc__)
    commands = parser.add_subparsers(dest="benchmark", required=True)
    sfm_parser = commands.add_parser("sfm", help="camera accuracy and time against pycolmap's defaults")
    sfm_parser.add_argument("--scene", required=True, help="a folder with images/ and gt_cameras/ (Strecha format)")
    sfm_parser.add_argument("--preset", default="standard", help="the engine preset to measure")
    sfm_parser.add_argument("--out", help="the JSON file to write (default bench/out/sfm-<scene>.json)")
    sfm_parser.add_argument("--no-baseline", action="store_true", help="skip the pycolmap-defaults baseline")
    args = parser.parse_args(argv)
    return {"sfm": sfm.main}[args.benchmark](args)


sys.exit(main())
