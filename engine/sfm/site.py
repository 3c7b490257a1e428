"""Photo sets of one site in one frame: each set joined to a set already in the site's frame by
what both saw.

The site's frame is the survey's when control points placed sets (``control.py``), else the
first set's. Every other set joins a set already in it, the one it shares the most with, by:

- **shared photos** (two or more, the same pixels in both sets, registered in both): the
  rotation is the mean of the turns between the photo's two poses (the chordal mean, projected
  back onto a rotation), the scale and shift the least-squares fit of the photos' centres under
  it; a set photographed facade by facade joins its neighbour through the corner photos put in
  both folders;
- **shared ArUco markers** (three or more, not all on a line): the similarity that carries the
  corners of the markers it triangulated onto the other set's (Umeyama).

A set that shares too little stays in its own frame, and the reason says how much it shares.
"""

from dataclasses import dataclass, field

import numpy as np

from ..core.geometry import align_similarity
from ..records import SetJoin, SiteFrames


@dataclass(frozen=True)
class SetEvidence:
    """What one set offers for joining, in its own frame."""

    id: str
    in_survey: bool  # placed by control points: in the site's frame already
    markers: dict[int, np.ndarray] = field(default_factory=dict)  # marker -> its corners [4, 3]
    photos: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # pixels' hash -> (R, centre)
    names: dict[str, str] = field(default_factory=dict)  # pixels' hash -> the photo's name in this set


def join_sets(sets: list[SetEvidence], min_markers: int, min_photos: int = 2) -> SiteFrames:
    """Every set that can be joined, joined (see the module); ``min_markers`` 0 joins none."""
    if len(sets) < 2:
        return SiteFrames((), {})
    in_site = [s for s in sets if s.in_survey] or [sets[0]]
    waiting = [s for s in sets if s not in in_site]
    joins: list[SetJoin] = []
    need_markers = max(3, min_markers)
    while waiting and min_markers > 0:
        links = []
        for candidate in waiting:
            for anchor in in_site:
                photos = sorted(set(candidate.photos) & set(anchor.photos))
                markers = sorted(set(candidate.markers) & set(anchor.markers))
                if len(photos) >= min_photos:
                    links.append((1, len(photos), candidate, anchor, photos, markers))
                elif len(markers) >= need_markers:
                    links.append((0, len(markers), candidate, anchor, photos, markers))
        joined = None
        for _, _, candidate, anchor, photos, markers in sorted(links, key=lambda k: (-k[0], -k[1])):
            joined = by_photos(candidate, anchor, photos) if len(photos) >= min_photos else None
            joined = joined or by_markers(candidate, anchor, markers)
            if joined is not None:
                break
        if joined is None:
            break
        joins.append(joined)
        candidate = next(s for s in waiting if s.id == joined.id)
        waiting.remove(candidate)
        in_site.append(candidate)
    separate = {s.id: why_apart(s, in_site, min_markers, need_markers, min_photos) for s in waiting}
    return SiteFrames(tuple(joins), separate)


def by_photos(candidate: SetEvidence, anchor: SetEvidence, shared: list[str]) -> SetJoin | None:
    """The join through the photos both sets placed; None when their centres coincide."""
    r_set = np.array([candidate.photos[h][0] for h in shared])
    r_anchor = np.array([anchor.photos[h][0] for h in shared])
    c_set = np.array([candidate.photos[h][1] for h in shared])
    c_anchor = np.array([anchor.photos[h][1] for h in shared])
    # the same camera: R_anchor x_anchor + t_anchor is R_set x_set + t_set up to scale, so
    # directions turn by R_anchor^T R_set; the chordal mean of those turns
    u, _, vt = np.linalg.svd(np.einsum("kji,kjl->il", r_anchor, r_set))
    turn = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    spread_set = (c_set - c_set.mean(0)) @ turn.T
    spread_anchor = c_anchor - c_anchor.mean(0)
    norm = float((spread_set**2).sum())
    if norm <= 1e-18:
        return None
    scale = float((spread_anchor * spread_set).sum()) / norm
    if scale <= 0:
        return None
    shift = c_anchor.mean(0) - scale * turn @ c_set.mean(0)
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = scale * turn, shift
    rms = float(np.sqrt(np.mean(np.sum((c_set @ m[:3, :3].T + shift - c_anchor) ** 2, axis=1))))
    names = tuple(candidate.names.get(h, h[:12]) for h in shared)
    return SetJoin(candidate.id, anchor.id, m, (), rms, names)


def by_markers(candidate: SetEvidence, anchor: SetEvidence, shared: list[int]) -> SetJoin | None:
    """The join through the markers both sets triangulated; None when they lie on a line."""
    if len(shared) < 3:
        return None
    # every marker's four corners, not only its centre: its turn is known too
    source = np.concatenate([candidate.markers[m] for m in shared])
    target = np.concatenate([anchor.markers[m] for m in shared])
    spread = np.linalg.svd(target - target.mean(0), compute_uv=False)
    if spread[1] < 0.02 * spread[0]:
        return None  # on a line: the turn about it is unknown
    fit = align_similarity(source, target)
    rms = float(np.sqrt(np.mean(np.sum((fit.apply(source) - target) ** 2, axis=1))))
    return SetJoin(candidate.id, anchor.id, fit.matrix(), tuple(shared), rms)


def why_apart(s: SetEvidence, in_site: list[SetEvidence], min_markers: int, need_markers: int, min_photos: int) -> str:
    """Why ``s`` stays in its own frame, for the warning and ``site.json``."""
    if min_markers <= 0:
        return "joining sets is off (sfm.join-min-markers 0)"
    markers = max((len(set(s.markers) & set(a.markers)) for a in in_site), default=0)
    photos = max((len(set(s.photos) & set(a.photos)) for a in in_site), default=0)
    return (
        f"it shares {photos} placed photo(s) ({min_photos} needed) and {markers} ArUco marker(s) "
        f"({need_markers} needed, not all on a line) with the sets in the site's frame; put two or three "
        "photos of the overlap in both sets, or photograph markers both sets see"
    )
