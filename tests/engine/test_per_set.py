"""The loop every per-set stage shares (engine/stages/per_set.py): records in, records out, finished
sets kept, sets whose summary does not read back redone."""

import io
import json

from engine.cancel import CancelToken
from engine.records import DraftSet, SetRef, StageSets
from engine.reporting import Reporter, StageProgress
from engine.stages.per_set import run_sets

SETS = [SetRef("a", "north"), SetRef("b", "south")]


def progress_in(folder) -> StageProgress:
    reporter = Reporter(json_mode=True, cancel=CancelToken(), out=io.StringIO(), human=io.StringIO())
    return StageProgress("drafts", reporter, folder, resumed=False)


def parse(_, data) -> DraftSet:
    return DraftSet.from_json(data)


def test_finished_sets_are_kept_and_a_summary_that_does_not_read_back_is_redone(tmp_path):
    made = []

    def work_on(run) -> DraftSet:
        made.append(run.id)
        (run.work / "scratch.txt").write_text("x")
        return DraftSet(run.id, run.name, "metres", 0.01, (), round(0.5 * len(made), 1))

    first = run_sets(None, progress_in(tmp_path), SETS, work_on, parse, keep_partial=False)
    assert made == ["a", "b"] and [s.name for s in first] == ["north", "south"]
    assert all(isinstance(s, DraftSet) for s in first)
    # each set's file is its record's JSON, and the manifest lists them in set order
    assert json.loads((tmp_path / "a" / "drafts.json").read_text()) == first[0].to_json()
    manifest = StageSets.read(tmp_path, "drafts")
    assert [r.id for r in manifest.refs] == ["a", "b"] and list(manifest.sets) == [s.to_json() for s in first]

    # a rerun keeps both; a done.json an older version wrote without a field is not trusted
    again = run_sets(None, progress_in(tmp_path), SETS, work_on, parse, keep_partial=False)
    assert made == ["a", "b"] and again == first
    old = json.loads((tmp_path / "b" / "done.json").read_text())
    del old["units"]
    (tmp_path / "b" / "done.json").write_text(json.dumps(old))
    third = run_sets(None, progress_in(tmp_path), SETS, work_on, parse, keep_partial=False)
    assert made == ["a", "b", "b"] and third[0] == first[0] and third[1].seconds == 1.5
    assert DraftSet.from_json(json.loads((tmp_path / "b" / "done.json").read_text())) == third[1]
