"""Pair selection by retrieval (issue 36, item 3): visual words, similar photos found whatever
their names' order, the pairs growing linearly, a set never left in parts, real photos."""

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import run_engine

from engine.config import SfmConfig, section_fingerprint_values
from engine.sfm import retrieval

FOUNTAIN = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "strecha" / "fountain-P11"


def _walk(photos: int, seen: int = 5, per_feature: int = 20, seed: int = 0) -> tuple[list[np.ndarray], np.ndarray]:
    """Descriptors of ``photos`` photos along a walk past a wall of features: photo i sees the
    features of wall stretches i-seen//2 .. i+seen//2, each with noise, like SIFT on a facade. The
    photos come back shuffled, with their places on the walk."""
    rng = np.random.default_rng(seed)
    stretches = rng.uniform(0, 40, size=(photos + seen, per_feature, 128)).astype(np.float32)
    order = rng.permutation(photos)
    out = []
    for place in order:
        visible = stretches[place : place + seen].reshape(-1, 128)
        out.append(visible + rng.normal(0, 2.0, size=visible.shape).astype(np.float32))
    return out, order


def test_retrieval_finds_the_photos_that_overlap_whatever_their_order():
    descriptors, places = _walk(60)
    found = retrieval.retrieval_pairs(descriptors, neighbours=4, sequential=0, seed=0)
    chosen = {tuple(sorted((int(places[a]), int(places[b])))) for a, b in found.pairs}
    overlapping = {(p, p + d) for p in range(60) for d in (1, 2) if p + d < 60}  # share 4 or 3 of 5 stretches
    assert len(overlapping & chosen) / len(overlapping) >= 0.95
    assert len(found.pairs) <= 60 * 4 and found.bridges == 0
    far = [abs(int(places[a]) - int(places[b])) for a, b in found.pairs]
    assert max(far) <= 4  # nothing beyond what shares a stretch (4 apart share one of five)


def test_the_pairs_grow_linearly_with_the_photos():
    counts = [len(retrieval.retrieval_pairs(_walk(n)[0], neighbours=6, sequential=2, seed=0).pairs) for n in (30, 120)]
    assert counts[1] <= 4.2 * counts[0]  # 4x the photos; exhaustive would be 16.4x
    assert counts[1] < 120 * 8


def test_parts_that_share_nothing_are_bridged_by_their_most_similar_pair():
    scores = np.full((6, 6), 0.1)
    scores[:3, :3] = scores[3:, 3:] = 0.9
    scores[2, 4] = scores[4, 2] = 0.5
    np.fill_diagonal(scores, -1.0)
    pairs = retrieval.neighbour_pairs(scores, neighbours=2, sequential=0)
    assert retrieval.bridge_parts(scores, pairs) == 1
    assert (2, 4) in pairs and len(pairs) == 7


def test_photos_without_features_still_get_pairs():
    found = retrieval.retrieval_pairs([np.zeros((0, 128), np.float32)] * 5, neighbours=2, sequential=1, seed=0)
    assert found.words == 0 and found.bridges == 0 and len(found.pairs) >= 4  # one part: the mapper decides


def test_words_are_the_centres_of_separate_clusters():
    rng = np.random.default_rng(1)
    centres = rng.uniform(0, 200, size=(8, 128)).astype(np.float32)
    samples = np.concatenate([c + rng.normal(0, 1.0, size=(50, 128)).astype(np.float32) for c in centres])
    words = retrieval.learn_words(samples, 8, seed=0, iterations=10)
    nearest = np.linalg.norm(words[:, None] - centres[None], axis=2).min(axis=0)
    assert np.all(nearest < 2.0)  # each true centre has a word on it (k-means may need the re-seeding)


def test_the_matching_options_at_their_defaults_leave_the_sfm_fingerprint_as_before():
    values = section_fingerprint_values(SfmConfig())
    assert not {"matching", "retrieval_neighbours", "retrieval_sequential"} & set(values)
    chosen = SfmConfig()
    chosen.matching = "retrieval"
    assert section_fingerprint_values(chosen)["matching"] == "retrieval"


@pytest.mark.skipif(not FOUNTAIN.is_dir(), reason=f"the Strecha photos ({FOUNTAIN}) are absent")
def test_real_photos_in_shuffled_order_register_from_the_pairs_retrieval_chooses(tmp_path):
    from engine.bench.ground_truth import read_strecha_scene
    from engine.core.geometry import align_similarity

    folder = tmp_path / "fountain shuffled"
    folder.mkdir()
    order = [7, 2, 10, 0, 5, 8, 3, 1, 9, 6, 4]  # names no longer follow the walk
    for rank, n in enumerate(order):  # linked from the shared data, never copied
        (folder / f"{rank:02d} {n:04d}.jpg").symlink_to(FOUNTAIN / "images" / f"{n:04d}.jpg")
    job = tmp_path / "job"
    run = run_engine(
        "run",
        "--job",
        str(job),
        "--photos",
        f"fountain={folder}",
        "--until",
        "sfm",
        "--ingest.max-side",
        "768",
        "--sfm.matching",
        "retrieval",
        "--sfm.retrieval-neighbours",
        "3",
        "--sfm.retrieval-sequential",
        "0",
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    summary = json.loads((job / "sfm" / "fountain" / "sfm.json").read_text())
    assert summary["matching"] == "retrieval" and summary["pairs"] <= 33  # exhaustive: 55
    assert summary["registered"] == 11
    cameras = json.loads((job / "sfm" / "fountain" / "cameras.json").read_text())["images"]
    truth = read_strecha_scene(FOUNTAIN)
    ours, true = [], []
    for camera in cameras:
        m = np.array(camera["cam_from_world"])
        ours.append(-m[:3, :3].T @ m[:3, 3])
        true.append(truth[f"{Path(camera['name']).stem.split()[-1][-4:]}.jpg"].center)
    fit = align_similarity(np.array(ours), np.array(true))
    errors = np.linalg.norm(fit.apply(np.array(ours)) - np.array(true), axis=1)
    assert errors.max() < 0.02, errors  # metres; exhaustive matching of the same photos: see the test's note
