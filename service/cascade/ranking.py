"""Best of K by agreement: rank refined candidates by how close the others end up to them.

The K candidates start from K different support views.  Refined, the ones that started
near the truth tend to end near each other, while a candidate from a wrong view ends
alone.  So each candidate is scored by a kernel density of the candidates' rotations at
its own rotation, every candidate weighted by the selector's probability for it (softmax of
the K view logits): the mode of the selector-weighted refined rotations comes first.  The
refiner's confidence head ranked worse than the selector's order on LM-O; this needs no
learned ranker.
"""

from __future__ import annotations

import numpy as np

from ..geometry import rotation_angle


def pairwise_rotation_deg(rotations: np.ndarray) -> np.ndarray:
    """(K,3,3) rotations -> (K,K) angles between them in degrees (K is 3 to 7)."""
    R = np.asarray(rotations, float)
    return np.degrees([[rotation_angle(a, b) for b in R] for a in R])


def consensus_scores(rotations: np.ndarray, logits, tau_deg: float) -> np.ndarray:
    """Per candidate, sum_j p_j exp(-(angle(R_i, R_j) / tau)^2), p = softmax(logits) over
    the K candidates."""
    lg = np.asarray(logits, float)
    p = np.exp(lg - lg.max())
    p = p / p.sum()
    kernel = np.exp(-(pairwise_rotation_deg(rotations) / float(tau_deg)) ** 2)
    return kernel @ p


def consensus_order(rotations: np.ndarray, logits, tau_deg: float) -> np.ndarray:
    """Candidate indices, highest consensus score first; ties keep the given order.  Without
    a finite selector logit for every candidate (external priors, `init="template"`) the
    given order is kept: with equal weights the agreement alone ranked the template
    candidates worse than their initialiser's own order did on LM-O."""
    lg = np.asarray(logits, float)
    if not (lg.size and np.all(np.isfinite(lg))):
        return np.arange(len(lg))
    return np.argsort(-consensus_scores(rotations, lg, tau_deg), kind="stable")
