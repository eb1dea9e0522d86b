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
