"""Running the engine from a benchmark: the checkout's ``python -m engine run``, as a user would."""

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def run_engine(job: Path, *options: str, what: str) -> None:
    """``python -m engine run --job JOB --json OPTIONS...`` from the checkout; RuntimeError with the
    engine's last output when it fails (``what``: the photos or the step, for the message)."""
    command = [sys.executable, "-m", "engine", "run", "--job", str(job), "--json", *options]
    done = subprocess.run(command, cwd=REPO, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"the engine failed on {what}:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
