"""Progress reporting: throttling, phases and the time-left estimate."""

import io
import time

from engine.cancel import CancelToken
from engine.core import protocol
from engine.reporting import Reporter, StageProgress


def _progress(tmp_path, interval=0.0):
    out = io.StringIO()
    reporter = Reporter(json_mode=True, cancel=CancelToken(), out=out, human=io.StringIO())
    return StageProgress("sfm", reporter, tmp_path, False, min_interval_s=interval), out


def _sent(out) -> list:
    return [protocol.decode(line) for line in out.getvalue().splitlines()]


def test_eta_follows_the_current_phase(tmp_path):
    progress, out = _progress(tmp_path)
    progress.update(0, 10, "features")
    time.sleep(0.2)
    progress.update(5, 10, "features")  # 0.2 s for 5 items: about 0.2 s left
    progress.update(10, 10, "features")
    progress.update(0, 100, "matching")  # a new phase: no estimate from the old rate
    time.sleep(0.1)
    progress.update(50, 100, "matching")
    sent = _sent(out)
    assert [(m.done, m.total) for m in sent] == [(0, 10), (5, 10), (10, 10), (0, 100), (50, 100)]
    assert sent[0].eta_s is None and 0.1 <= sent[1].eta_s <= 0.4 and sent[2].eta_s is None
    assert sent[3].eta_s is None and 0.05 <= sent[4].eta_s <= 0.3


def test_updates_are_throttled_but_not_the_last(tmp_path):
    progress, out = _progress(tmp_path, interval=10.0)
    for done in range(0, 101):
        progress.update(done, 100)
    assert [m.done for m in _sent(out)] == [0, 100]
