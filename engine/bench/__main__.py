"""``python -m engine.bench <benchmark> ...``: print a table, write JSON. Each benchmark module
owns its options (``add_arguments``), its one-line ``HELP`` and its ``main(args)``."""

import argparse
import sys

from . import control, depth, drafts, extract, field, fusion, heldout, ipsa, labels, scaling, sfm, workers

BENCHMARKS = {
    "sfm": sfm,
    "depth": depth,
    "field": field,
    "ipsa": ipsa,
    "extract": extract,
    "labels": labels,
    "heldout": heldout,
    "drafts": drafts,
    "control": control,
    "fusion": fusion,
    "scaling": scaling,
    "workers": workers,
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m engine.bench", description="Benchmarks: a table, and JSON.")
    commands = parser.add_subparsers(dest="benchmark", required=True)
    for name, module in BENCHMARKS.items():
        module.add_arguments(commands.add_parser(name, help=module.HELP))
    args = parser.parse_args(argv)
    return BENCHMARKS[args.benchmark].main(args)


sys.exit(main())
