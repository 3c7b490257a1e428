"""Benchmarks: commands that print a table and write JSON, each against a baseline run
in the same process on the same machine (``python -m engine.bench <name> ...``)."""
