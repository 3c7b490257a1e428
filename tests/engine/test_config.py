"""Presets, overrides and the command-line options generated from the dataclasses."""

import argparse
import json
from pathlib import Path

import pytest

from engine.config import (
    PRESETS,
    add_config_arguments,
    build_config,
    config_to_dict,
    overrides_from_args,
    section_fingerprint_values,
)
from engine.errors import EngineError


def test_presets_differ_where_they_should():
    sizes = {name: build_config(name).ingest.max_side for name in PRESETS}
    assert sizes == {"draft": 1024, "standard": 1600, "high": 3200}


def test_overrides_are_coerced_and_win_over_the_preset():
    config = build_config("high", {"ingest": {"max_side": "512", "jpeg_quality": 90}})
    assert config.ingest.max_side == 512 and config.ingest.jpeg_quality == 90


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"sfm2": {"x": 1}}, "configuration names an unknown stage 'sfm2'"),
        ({"ingest": {"max_sides": 1}}, "unknown option ingest.max_sides"),
        ({"ingest": {"max_side": "big"}}, "option ingest.max-side must be int, got 'big'"),
        ({"ingest": {"max_side": 1.5}}, "option ingest.max-side must be int, got 1.5"),
        ({"field": {"optimizer": "sgd"}}, "option field.optimizer must be one of adam, adamw, got 'sgd'"),
        (
            {"sfm": {"share_intrinsics": "bogus"}},
            "option sfm.share-intrinsics must be one of auto, yes, no, got 'bogus'",
        ),
        ({"mesh": {"method": 3}}, "option mesh.method must be one of mvs, fusion, density, got 3"),
        (
            {"depth": {"best_k": 5}},
            "depth.best-k (5) is more than depth.neighbours (4), the photos each photo is matched against",
        ),
        (
            {"depth": {"neighbours": 2, "min_consistent": 3}},
            "depth.min-consistent (3) is more than depth.neighbours (2), the photos each photo is matched against",
        ),
        (
            {"field": {"proposal_samples": "64,x"}},
            "option field.proposal-samples must be whole numbers separated by commas, got '64,x'",
        ),
        ({"field": {"proposal_samples": [64, 1]}}, "option field.proposal-samples must be each 2 to 4096, got 1"),
        (
            {"field": {"proposal_samples": [64.5]}},
            "option field.proposal-samples must be whole numbers separated by commas, got [64.5]",
        ),
        (
            {"export": {"typed_scale": "east=0"}},
            "option export.typed-scale must be SET=FACTOR pairs with positive factors, got 'east=0'",
        ),
        (
            {"export": {"typed_scale": "=1.5"}},
            "option export.typed-scale must be SET=FACTOR pairs with positive factors, got '=1.5'",
        ),
        (
            {"export": {"typed_scale": [["east", "1.5"]]}},
            "option export.typed-scale must be SET=FACTOR pairs with positive factors, got [['east', '1.5']]",
        ),
        (
            {"export": {"typed_scale": [["east", 1.5, 2]]}},
            "option export.typed-scale must be SET=FACTOR pairs with positive factors, got [['east', 1.5, 2]]",
        ),
        (
            {"sfm": {"scale_bar_ids": "3,3", "scale_bar_m": 0.5}},
            "the scale bar 3,3 / 0.5 m is not two different marker ids and a positive distance",
        ),
    ],
)
def test_bad_overrides_are_refused(overrides, message):
    with pytest.raises(EngineError) as info:
        build_config("draft", overrides)
    assert info.value.code == "JOB_INVALID" and info.value.message == message


def test_list_options_are_tuples_from_the_command_line_and_from_job_json_alike(tmp_path):
    parser = argparse.ArgumentParser()
    add_config_arguments(parser)
    args = parser.parse_args(["--field.proposal-samples", "96, 48", "--sfm.scale-bar-ids", "3,7"])
    config = build_config("draft", {**overrides_from_args(args), "sfm": {"scale_bar_ids": "3,7", "scale_bar_m": 1.25}})
    assert config.field.proposal_samples == (96, 48) and config.sfm.scale_bar_ids == (3, 7)
    saved = json.loads(json.dumps(config_to_dict(config)))  # job.json writes lists
    again = build_config("draft", {"field": saved["field"], "sfm": saved["sfm"]})
    assert again.field.proposal_samples == (96, 48) and again.sfm.scale_bar_ids == (3, 7)
    assert build_config("draft", {"sfm": {"scale_bar_ids": ""}}).sfm.scale_bar_ids == ()
    assert "(each 2 to 4096; default 64,32 before the preset)" in " ".join(parser.format_help().split())
    # a stage's fingerprint describes a list as the comma string it was stored as before it was a list
    assert section_fingerprint_values(build_config("draft").sfm)["scale_bar_ids"] == ""
    assert section_fingerprint_values(config.field)["proposal_samples"] == "96,48"


def test_typed_scales_are_pairs_from_the_command_line_job_json_and_an_older_job_alike():
    parser = argparse.ArgumentParser()
    add_config_arguments(parser)
    args = parser.parse_args(["--export.typed-scale", "west=2, east-wall=0.6532,west=3"])
    config = build_config("draft", overrides_from_args(args))
    # sorted by set, the last of a set's pairs wins
    assert config.export.typed_scale == (("east-wall", 0.6532), ("west", 3.0))
    assert config.export.scale_of("west") == 3.0 and config.export.scale_of("north") is None
    saved = json.loads(json.dumps(config_to_dict(config)))  # job.json writes [[set, factor], ...]
    assert saved["export"]["typed_scale"] == [["east-wall", 0.6532], ["west", 3.0]]
    assert build_config("draft", {"export": saved["export"]}).export.typed_scale == config.export.typed_scale
    # a job.json written when the option was a string reads the same, and fingerprints as it did
    older = build_config("draft", {"export": {"typed_scale": "east-wall=0.6532,west=3"}})
    assert older.export.typed_scale == config.export.typed_scale
    assert section_fingerprint_values(older.export)["typed_scale"] == "east-wall=0.6532,west=3"
    assert section_fingerprint_values(build_config("draft").export)["typed_scale"] == ""
    assert "--export.typed-scale SET=FACTOR,..." in parser.format_help()


def test_unknown_preset():
    with pytest.raises(EngineError) as info:
        build_config("ultra")
    assert info.value.hint == "choose one of draft, standard, high"


def test_command_line_options_come_from_the_dataclasses():
    parser = argparse.ArgumentParser()
    add_config_arguments(parser)
    args = parser.parse_args(["--ingest.max-side", "800", "--ingest.min-photos", "5"])
    assert overrides_from_args(args) == {"ingest": {"max_side": "800", "min_photos": "5"}}
    assert "long side of the working images" in parser.format_help()


def test_a_choice_option_shows_its_values_on_the_command_line():
    parser = argparse.ArgumentParser()
    add_config_arguments(parser)
    help_text = parser.format_help()
    assert "--mesh.method mvs|fusion|density" in help_text
    assert "--field.optimizer adam|adamw" in help_text
    assert build_config("draft", {"mesh": {"method": "density"}}).mesh.method == "density"


def test_the_names_both_sides_share_match_the_engine():
    from engine.core import names
    from engine.stages import PIPELINE

    assert tuple(PRESETS) == tuple(n for n, _, _ in names.PRESETS)
    assert tuple(s.NAME for s in PIPELINE) == names.STAGES
    assert [n for n, _, _ in names.STOP_AFTER] == list(names.STAGES[:-3])  # texture/drafts/export: run to the end
    assert names.default_set_name(Path("/site/Images")) == "site" and names.default_set_name(Path("/")) == "photos"
    assert names.parse_scale_bar(" 3, 7") == (3, 7)
    assert names.parse_scale_bar("3,3") is None and names.parse_scale_bar("a,b") is None


def test_word_options_take_the_words_of_their_type():
    import dataclasses

    from engine.config import choices_of, stage_sections

    words = {
        f"{stage}.{spec.name}": choices_of(spec)
        for stage, cls in stage_sections().items()
        for spec in dataclasses.fields(cls)
        if choices_of(spec)
    }
    assert words["field.optimizer"] == ("adam", "adamw") and words["mesh.method"] == ("mvs", "fusion", "density")
    assert words["sfm.matching"] == ("auto", "exhaustive", "sequential", "retrieval")
    assert len(words) == 9
    for stage, cls in stage_sections().items():
        for spec in dataclasses.fields(cls):
            if choices_of(spec):
                assert spec.default in choices_of(spec), f"{stage}.{spec.name}"


def test_help_texts_say_what_an_option_does_not_what_it_measured():
    # measured figures go stale in --help; they live in docs/benchmarks.md
    import dataclasses
    import re

    from engine.config import stage_sections

    figures = re.compile(r"\bdB\b|engine\.bench|\d+(\.\d+)? ?mm\b|\d seeds\b")
    stale = [
        f"{stage}.{spec.name}"
        for stage, cls in stage_sections().items()
        for spec in dataclasses.fields(cls)
        if figures.search(spec.metadata["help"])
    ]
    assert stale == []
