"""Featuremetric refinement of the sparse model's points over the posed support views.

Triangulated keypoints sit outside the object's surface on average: a keypoint on an
occluding contour is not one 3D point seen from two views, and the intersection of the
two tangent rays lies off the surface (LM-O's ape: median 2.8 mm further from the
object's centre than the surface, and the featuremetric alignment from the true pose
then lands 2.6 % too far; docs/experiments.md).  With the support poses fixed, each
point is moved (Levenberg-Marquardt, Cauchy loss, 3 parameters per point) so that the
dense descriptor maps of every support view looking at it from within `cone_deg` of its
observing views' mean direction agree, at its projections, with its descriptor; then its
descriptor becomes the mean of those views' samples that agree with it (cosine above
`keep_cos`), and the two steps alternate (PixSfM's featuremetric point adjustment with
the poses known).  A contour point is seen at the object's edge from one side and on
other parts of it from others, so the views that did not detect it pull it back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import project, projection_jacobian
from .xfeat import sample_map, sample_map_grad


@dataclass
class DenseView:
    """One support view's dense descriptor map and the camera it is sampled in."""

    dense: np.ndarray  # (C, h, w) stride-8 map
    K: np.ndarray  # intrinsics in the map's resized-image pixels
    pose: np.ndarray  # (3, 4) object -> this camera


def point_views(point_dirs: np.ndarray, view_dirs: np.ndarray, cone_deg: float) -> np.ndarray:
    """(P, V) which views look at each point from within `cone_deg` of its direction."""
    return point_dirs @ view_dirs.T >= np.cos(np.radians(cone_deg))


def _normal_equations(X: np.ndarray, D: np.ndarray, views: list[DenseView],
                      see: np.ndarray, s2: float):
    """Per point: Cauchy cost, (3, 3) Gauss-Newton matrix and gradient over its views."""
    P = len(X)
    cost, H, g = np.zeros(P), np.zeros((P, 3, 3)), np.zeros((P, 3))
    for v, view in enumerate(views):
        idx = np.flatnonzero(see[:, v])
        if len(idx) == 0:
            continue
        Pc = X[idx] @ view.pose[:, :3].T + view.pose[:, 3]
        val, grad = sample_map_grad(view.dense, project(view.K, Pc))
        r = val - D[idx]
        r2 = (r * r).sum(1)
        w = 1.0 / (1.0 + r2 / s2)
        J = grad @ (projection_jacobian(view.K, Pc) @ view.pose[:, :3])  # (n, C, 3)
        wJ = J * w[:, None, None]
        H[idx] += np.einsum("nca,ncb->nab", wJ, J)
        g[idx] += np.einsum("nca,nc->na", wJ, r)
        cost[idx] += s2 * np.log1p(r2 / s2)
    return cost, H, g


def adjust_points(X: np.ndarray, D: np.ndarray, views: list[DenseView], see: np.ndarray, *,
                  iters: int = 10, loss_scale: float = 0.3) -> np.ndarray:
    """`X` (P, 3) moved so that the views in `see` (P, V) agree with the descriptors `D`
    (P, C) at the points' projections: `iters` Levenberg-Marquardt steps, each point on
    its own (a step that raises a point's cost is rejected and its damping raised)."""
    X = np.array(X, float)
    s2 = loss_scale ** 2
    lam = np.full(len(X), 1e-3)
    cost, H, g = _normal_equations(X, D, views, see, s2)
    eye = np.eye(3)
    for _ in range(iters):
        diag = np.einsum("nii->ni", H)[:, :, None] * eye + 1e-9 * eye
        step = -np.linalg.solve(H + lam[:, None, None] * diag, g[..., None])[..., 0]
        X_new = X + step
        cost_new, H_new, g_new = _normal_equations(X_new, D, views, see, s2)
        ok = cost_new < cost
        X[ok], cost[ok], H[ok], g[ok] = X_new[ok], cost_new[ok], H_new[ok], g_new[ok]
        lam = np.where(ok, np.maximum(lam / 3.0, 1e-7), lam * 4.0)
    return X


def view_descriptors(X: np.ndarray, D: np.ndarray, views: list[DenseView], see: np.ndarray,
                     keep_cos: float = 0.5) -> np.ndarray:
    """(P, C) unit mean of the views' samples at each point's projections that agree with
    its descriptor `D` (cosine above `keep_cos`); `D` where none does."""
    acc = np.zeros(D.shape, np.float64)
    for v, view in enumerate(views):
        idx = np.flatnonzero(see[:, v])
        if len(idx) == 0:
            continue
        s = sample_map(view.dense, project(view.K, X[idx] @ view.pose[:, :3].T + view.pose[:, 3]))
        agree = (s * D[idx]).sum(1) > keep_cos
        np.add.at(acc, idx[agree], s[agree])
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    out = np.where(norm > 0, acc / np.maximum(norm, 1e-12), D)
    return out.astype(np.float32)


def refine_points(X: np.ndarray, D: np.ndarray, views: list[DenseView], point_dirs: np.ndarray,
                  view_dirs: np.ndarray, *, cone_deg: float = 50.0, rounds: int = 3,
                  iters: int = 10, loss_scale: float = 0.3,
                  keep_cos: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """(points, descriptors) after `rounds` point adjustments, the descriptors re-read
    from the views between two rounds; `point_dirs` (P, 3) and `view_dirs` (V, 3) are unit
    viewing directions (a point's: the mean of its observing views')."""
    see = point_views(point_dirs, view_dirs, cone_deg)
    X, D = np.array(X, float), np.asarray(D, np.float32)
    for r in range(rounds):
        if r:
            D = view_descriptors(X, D, views, see, keep_cos)
        X = adjust_points(X, D, views, see, iters=iters, loss_scale=loss_scale)
    return X, D
