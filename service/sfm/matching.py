"""Mutual nearest-neighbour matching of unit descriptors, and the pairs to match."""

from __future__ import annotations

import itertools

import numpy as np


def mutual_nearest(d1: np.ndarray, d2: np.ndarray, min_similarity: float,
                   ratio: float = 1.0) -> np.ndarray:
    """(M, 2) index pairs (i in d1, j in d2) that are each other's most similar descriptor
    with cosine similarity at least `min_similarity`; with `ratio` < 1, also nearer than
    `ratio` times i's second nearest (Lowe's test on descriptor distances)."""
    if len(d1) == 0 or len(d2) == 0:
        return np.zeros((0, 2), np.uint32)
    sim = d1 @ d2.T
    j_of = np.argmax(sim, 1)
    i_of = np.argmax(d2 @ d1.T, 1)  # a second product: argmax along rows is ~30x faster
    rows = np.arange(len(d1))
    ok = (i_of[j_of] == rows) & (sim[rows, j_of] >= min_similarity)
    if ratio < 1.0 and sim.shape[1] > 1:
        top2 = -np.partition(-sim, 1, axis=1)[:, :2]  # the two highest similarities
        ok &= (2.0 - 2.0 * top2[:, 0]) < ratio ** 2 * (2.0 - 2.0 * top2[:, 1])
    return np.stack([rows[ok], j_of[ok]], 1).astype(np.uint32)


def all_pairs(n: int) -> list[tuple[int, int]]:
    """Every unordered pair (i < j) of `n` views."""
    return list(itertools.combinations(range(n), 2))


def mutual_counts(descriptors: list[np.ndarray], min_similarity: float) -> np.ndarray:
    """(n, n) number of mutual nearest neighbours at cosine >= `min_similarity` between
    every two views' unit descriptors (symmetric, zero diagonal): how much two views
    have in common, to choose the pairs a costlier matcher sees."""
    n = len(descriptors)
    counts = np.zeros((n, n), int)
    for i, j in all_pairs(n):
        counts[i, j] = counts[j, i] = len(mutual_nearest(descriptors[i], descriptors[j],
                                                         min_similarity))
    return counts


def nearest_pairs(counts: np.ndarray, per_view: int) -> list[tuple[int, int]]:
    """The pairs (i < j) that link each view to its `per_view` views with the highest
    `counts` (either view's choice suffices); every pair when `per_view` reaches n - 1."""
    n = len(counts)
    if per_view >= n - 1:
        return all_pairs(n)
    scores = counts.astype(float).copy()
    np.fill_diagonal(scores, -np.inf)
    chosen = set()
    for i in range(n):
        for j in np.argsort(-scores[i], kind="stable")[:per_view]:
            chosen.add((min(i, int(j)), max(i, int(j))))
    return sorted(chosen)

