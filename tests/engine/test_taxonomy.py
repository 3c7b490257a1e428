"""The shared taxonomy: stable, dense ids, distinct colours, the CMP mapping."""

import pytest

from engine.core import taxonomy


@pytest.mark.parametrize("classes", [taxonomy.ELEMENTS, taxonomy.DAMAGES])
def test_ids_are_dense_and_keys_and_colours_unique(classes):
    assert [c.id for c in classes] == list(range(len(classes)))
    assert len({c.key for c in classes}) == len(classes)
    assert len({c.colour for c in classes}) == len(classes)
    assert classes[0].colour == (0, 0, 0)


def test_the_issue_lists_classes_exist():
    for key in (
        "background",
        "ground",
        "wall",
        "roof",
        "column",
        "bracket_set",
        "beam",
        "opening",
        "ornament",
        "inscription",
        "vegetation",
    ):
        taxonomy.element(key)
    assert [d.key for d in taxonomy.DAMAGES] == ["none", "crack", "spalling", "biological", "weathering"]
    with pytest.raises(KeyError, match="unknown element class 'dougong'; one of background, ground"):
        taxonomy.element("dougong")


def test_cmp_facade_labels_map_onto_elements():
    assert sorted(taxonomy.CMP_FACADE_TO_ELEMENT) == list(range(1, 13))
    mapped = {taxonomy.ELEMENTS[i].key for i in taxonomy.CMP_FACADE_TO_ELEMENT.values()}
    assert mapped == {"background", "wall", "opening", "ornament", "column"}
    assert taxonomy.ELEMENTS[taxonomy.CMP_FACADE_TO_ELEMENT[11]].key == "column"  # pillar
