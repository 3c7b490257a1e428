"""The one definition of Yingzao's semantic classes: building elements and damage.

Standard library only: the add-on imports this module inside Blender (sample scenes,
import, colour-by-label), the engine everywhere labels appear (segmentation heads,
the semantic field, per-face labels, the condition report). Ids are stable: they are
stored in label masks, weights and result packages, so a class may be added at the
end but never renumbered.
"""

from dataclasses import dataclass


@dataclass(frozen=True)
class LabelClass:
    id: int
    key: str  # stable machine name, used in files and object names
    name: str  # what a heritage modeler reads
    colour: tuple[int, int, int]  # sRGB 0-255, for masks, previews and colour-by-label


ELEMENTS: tuple[LabelClass, ...] = (
    LabelClass(0, "background", "Background", (0, 0, 0)),
    LabelClass(1, "ground", "Ground / paving", (128, 128, 128)),
    LabelClass(2, "wall", "Wall / masonry", (196, 160, 120)),
    LabelClass(3, "roof", "Roof", (90, 60, 140)),
    LabelClass(4, "column", "Column", (200, 40, 40)),
    LabelClass(5, "bracket_set", "Bracket set (dougong)", (240, 160, 20)),
    LabelClass(6, "beam", "Timber beam / lintel", (150, 90, 40)),
    LabelClass(7, "opening", "Opening (door / window)", (40, 120, 220)),
    LabelClass(8, "ornament", "Ornament / carving", (230, 80, 200)),
    LabelClass(9, "inscription", "Inscription", (255, 255, 0)),
    LabelClass(10, "vegetation", "Vegetation", (40, 170, 60)),
    LabelClass(11, "stele", "Stele / stone tablet", (160, 200, 210)),
)

DAMAGES: tuple[LabelClass, ...] = (
    LabelClass(0, "none", "No damage", (0, 0, 0)),
    LabelClass(1, "crack", "Crack", (255, 0, 0)),
    LabelClass(2, "spalling", "Spalling / material loss", (255, 140, 0)),
    LabelClass(3, "biological", "Biological growth (moss, lichen)", (0, 200, 0)),
    LabelClass(4, "weathering", "Weathering / discolouration", (150, 110, 60)),
)

ELEMENT_BY_KEY = {c.key: c for c in ELEMENTS}
DAMAGE_BY_KEY = {c.key: c for c in DAMAGES}

# CMP Facade Database label ids (label_names.txt: 1 background, 2 facade, 3 window,
# 4 door, 5 cornice, 6 sill, 7 balcony, 8 blind, 9 deco, 10 molding, 11 pillar,
# 12 shop) onto element ids.
CMP_FACADE_TO_ELEMENT: dict[int, int] = {
    1: ELEMENT_BY_KEY["background"].id,
    2: ELEMENT_BY_KEY["wall"].id,
    3: ELEMENT_BY_KEY["opening"].id,
    4: ELEMENT_BY_KEY["opening"].id,
    5: ELEMENT_BY_KEY["ornament"].id,
    6: ELEMENT_BY_KEY["ornament"].id,
    7: ELEMENT_BY_KEY["ornament"].id,
    8: ELEMENT_BY_KEY["opening"].id,
    9: ELEMENT_BY_KEY["ornament"].id,
    10: ELEMENT_BY_KEY["ornament"].id,
    11: ELEMENT_BY_KEY["column"].id,
    12: ELEMENT_BY_KEY["opening"].id,
}


def element(key: str) -> LabelClass:
    """The element class named ``key``; KeyError naming the valid keys otherwise."""
    try:
        return ELEMENT_BY_KEY[key]
    except KeyError:
        raise KeyError(f"unknown element class {key!r}; one of {', '.join(ELEMENT_BY_KEY)}") from None


def damage(key: str) -> LabelClass:
    try:
        return DAMAGE_BY_KEY[key]
    except KeyError:
        raise KeyError(f"unknown damage class {key!r}; one of {', '.join(DAMAGE_BY_KEY)}") from None
