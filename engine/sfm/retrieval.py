"""Which photos of a large set to match: image retrieval by visual words (issue 36, item 3).

Matching every pair costs n(n-1)/2 verifications, 28 680 for 240 photos; sequential pairs
assume the photos' names follow the walk, which two cameras or two campaigns in one folder
break. Retrieval finds each photo's likely partners from what it shows, so the pairs grow
linearly with the set and do not depend on its order:

- a visual vocabulary is learnt from the set's own SIFT descriptors (k-means), as the
  vocabulary-tree retrieval of COLMAP does with a vocabulary trained beforehand (none can be
  downloaded here, and a set's own words fit its site best);
- every photo becomes a histogram of its descriptors' nearest words, weighted by tf-idf
  (Sivic and Zisserman, "Video Google", 2003) with the square root of the counts, which damps
  repeated structure (a row of identical windows; Jégou et al., "On the burstiness of visual
  elements", 2009);
- the pairs are each photo's most similar photos by cosine similarity, its next few photos by
  name (most sets are taken in order), and, where those leave the set in parts, the most
  similar pair between the parts, so the mapper can reach every photo.

COLMAP stores SIFT descriptors L1-normalised and square-rooted ("RootSIFT"), so the Euclidean
distance between them, used for the words, is the Hellinger distance of the gradients.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

# Descriptors read a photo: enough to tell photos apart (a photo's histogram is stable from a
# few hundred words on) and cheap to assign (240 photos x 1500 descriptors to 2048 words is
# about 90 GFLOP, a few seconds on 2 cores).
DESCRIPTORS_PER_IMAGE = 1500
MAX_WORDS = 2048
TRAINING_DESCRIPTORS = 60000
KMEANS_ITERATIONS = 8
SEED_POOL = 3  # samples a word the k-means++ seeds are drawn from
_CHUNK = 8192


@dataclass(frozen=True)
class Retrieval:
    """What retrieval found for a set: the pairs (indices into its names, ``a < b``) and the
    figures the sfm summary and the scaling benchmark report."""

    pairs: tuple[tuple[int, int], ...]
    words: int
    bridges: int  # pairs added to join parts of the set that the neighbours left apart
    seconds: float


def nearest_word(descriptors: np.ndarray, words: np.ndarray) -> np.ndarray:
    """Index of each descriptor's nearest word (squared Euclidean), a chunk at a time."""
    norms = (words * words).sum(axis=1)
    out = np.empty(len(descriptors), dtype=np.int64)
    for start in range(0, len(descriptors), _CHUNK):
        chunk = descriptors[start : start + _CHUNK]
        out[start : start + len(chunk)] = np.argmin(norms[None, :] - 2.0 * (chunk @ words.T), axis=1)
    return out


def learn_words(samples: np.ndarray, count: int, seed: int, iterations: int = KMEANS_ITERATIONS) -> np.ndarray:
    """``count`` visual words [count, 128]: Lloyd's k-means from k-means++ seeds; a word that
    loses all its descriptors is moved to a random sample."""
    rng = np.random.default_rng(seed)
    count = min(count, len(np.unique(samples, axis=0)))
    words = seed_words(samples, count, rng)
    for _ in range(iterations):
        nearest = nearest_word(samples, words)
        sums = np.zeros_like(words)
        np.add.at(sums, nearest, samples)
        counts = np.bincount(nearest, minlength=count)
        empty = counts == 0
        words[~empty] = sums[~empty] / counts[~empty, None]
        if empty.any():
            words[empty] = samples[rng.choice(len(samples), int(empty.sum()), replace=False)]
    return words


def seed_words(samples: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeds (Arthur and Vassilvitskii, 2007): each next seed drawn with probability
    proportional to the squared distance to the nearest seed so far, from at most 3 samples a
    seed (the draw's cost grows with samples x seeds)."""
    pool = samples[rng.choice(len(samples), min(len(samples), SEED_POOL * count), replace=False)]
    words = np.empty((count, samples.shape[1]), dtype=np.float32)
    words[0] = pool[rng.integers(len(pool))]
    nearest = ((pool - words[0]) ** 2).sum(axis=1)
    for k in range(1, count):
        total = nearest.sum()
        pick = rng.choice(len(pool), p=nearest / total) if total > 0 else rng.integers(len(pool))
        words[k] = pool[pick]
        nearest = np.minimum(nearest, ((pool - words[k]) ** 2).sum(axis=1))
    return words


def similarity(histograms: np.ndarray) -> np.ndarray:
    """Cosine similarity [n, n] of the photos' word counts [n, words]: square-rooted counts
    weighted by each word's inverse document frequency, L2-normalised; the diagonal is -1."""
    present = (histograms > 0).sum(axis=0)
    idf = np.log(len(histograms) / np.maximum(present, 1))
    weighted = np.sqrt(histograms) * idf[None, :]
    weighted /= np.maximum(np.linalg.norm(weighted, axis=1, keepdims=True), 1e-12)
    scores = weighted @ weighted.T
    np.fill_diagonal(scores, -1.0)
    return scores


def photo_similarity(descriptors: list[np.ndarray], seed: int) -> tuple[np.ndarray, int]:
    """The photos' similarity matrix from their descriptors, and the number of words learnt (0,
    and no similarity, when no photo has a feature: the mapper then says the set cannot be placed)."""
    rng = np.random.default_rng(seed)
    if not any(len(d) for d in descriptors):
        return np.zeros((len(descriptors), len(descriptors))), 0
    pool = np.concatenate([d for d in descriptors if len(d)], axis=0)
    training = pool[rng.choice(len(pool), min(len(pool), TRAINING_DESCRIPTORS), replace=False)]
    count = int(min(MAX_WORDS, max(64, len(training) // 30)))
    words = learn_words(training, count, seed)
    histograms = np.zeros((len(descriptors), len(words)), dtype=np.float64)
    for row, d in enumerate(descriptors):
        if len(d):
            histograms[row] = np.bincount(nearest_word(d, words), minlength=len(words))
    return similarity(histograms), len(words)


def neighbour_pairs(scores: np.ndarray, neighbours: int, sequential: int) -> set[tuple[int, int]]:
    """Each photo with its ``neighbours`` most similar photos and its ``sequential`` successors by
    name; pairs as ``(a, b)`` with ``a < b``."""
    n = len(scores)
    pairs: set[tuple[int, int]] = set()
    top = min(neighbours, n - 1)
    if top > 0:
        best = np.argsort(-scores, axis=1, kind="stable")[:, :top]
        for a in range(n):
            pairs.update((min(a, int(b)), max(a, int(b))) for b in best[a])
    for a in range(n):
        pairs.update((a, b) for b in range(a + 1, min(n, a + 1 + sequential)))
    return pairs


def _components(n: int, pairs: set[tuple[int, int]]) -> np.ndarray:
    """A component label per photo of the graph ``pairs`` (union-find)."""
    parent = list(range(n))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in pairs:
        parent[root(a)] = root(b)
    return np.array([root(i) for i in range(n)])


def bridge_parts(scores: np.ndarray, pairs: set[tuple[int, int]]) -> int:
    """Add to ``pairs`` the most similar pair between the part holding photo 0's component and
    each other part, until the graph is one; returns how many pairs were added."""
    added = 0
    while True:
        labels = _components(len(scores), pairs)
        if len(set(labels.tolist())) <= 1:
            return added
        inside = labels == labels[0]
        across = np.where(inside[:, None] & ~inside[None, :], scores, -np.inf)
        a, b = np.unravel_index(int(np.argmax(across)), across.shape)
        pairs.add((min(int(a), int(b)), max(int(a), int(b))))
        added += 1


def retrieval_pairs(descriptors: list[np.ndarray], *, neighbours: int, sequential: int, seed: int) -> Retrieval:
    """The pairs of a set's photos to match, chosen from their SIFT descriptors (float32
    [m, 128] a photo, in the photos' name order: :func:`colmap.read_descriptors`)."""
    started = time.monotonic()
    scores, words = photo_similarity(descriptors, seed)
    pairs = neighbour_pairs(scores, neighbours, sequential)
    bridges = bridge_parts(scores, pairs)
    return Retrieval(tuple(sorted(pairs)), words, bridges, time.monotonic() - started)
