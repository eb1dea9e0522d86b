"""Featuremetric pose alignment (PixLoc-style) on a dense descriptor map.

`align` moves a camera pose so that the dense map's descriptors at the projected
3D points agree with the points' own descriptors: Levenberg-Marquardt on the
descriptor differences, a Cauchy loss per residual (iteratively reweighted),
the analytic Jacobian, and 6x6 normal equations.  The Jacobian of a point's C
residuals factors into the map's (C, 2) image gradient times the (2, 6)
derivative of its projection, so the normal equations are summed per point
from the weighted 2x2 products of the gradients: a step costs a few
multiply-adds per point and channel and never forms the (N C, 6) Jacobian.

The pose moves by a rotation about the camera centre, an image-plane shift in
units of the starting distance and a log change of the depth: the three
translation parameters then have one scale whatever the distance.
"""

from __future__ import annotations

import numpy as np

from ..geometry import axis_angle_to_matrix, make_pose, project, projection_jacobian, skew
from .xfeat import sample_map_grad


def _moved(pose: np.ndarray, x: np.ndarray, z: float) -> np.ndarray:
    R = axis_angle_to_matrix(x[:3]) @ pose[:, :3]
    t = pose[:, 3] + z * np.array([x[3], x[4], np.exp(x[5]) - 1.0])
    return make_pose(R, t)


def _cauchy(r2: np.ndarray, s2: float) -> tuple[float, np.ndarray]:
    """Cauchy cost s² log(1 + r²/s²) summed, and the IRLS weights 1 / (1 + r²/s²)."""
    q = r2 / s2
    return float(s2 * np.log1p(q).sum(dtype=np.float64)), 1.0 / (1.0 + q)


def align(dense: np.ndarray, K: np.ndarray, pose: np.ndarray, points: np.ndarray,
          descriptors: np.ndarray, *, iters: int = 30, loss_scale: float = 0.3,
          damping: float = 1e-3) -> np.ndarray:
    """The 3x4 pose (object -> camera of intrinsics `K`, in the pixels `dense` is sampled
    at) that aligns `points` (N, 3) to their `descriptors` (N, C) on the (C, h, w) stride-8
    map `dense`.  At most `iters` residual evaluations; a step that raises the cost is
    rejected and the damping raised."""
    pose = np.asarray(pose, float)
    X = np.asarray(points, float)
    D = np.asarray(descriptors, dense.dtype)
    if len(X) < 6:
        return pose
    z = float(pose[2, 3])
    s2 = loss_scale ** 2

    def evaluate(x):
        p = _moved(pose, x, z)
        P = X @ p[:, :3].T + p[:, 3]
        val, grad = sample_map_grad(dense, project(K, P))
        r = val - D
        return p, P, r, grad

    def pose_jacobian(x, p, P):
        """(N, 2, 6) derivatives of the points' projections by the six pose parameters."""
        dP = np.zeros((len(P), 3, 6))
        dP[:, :, :3] = -skew(P - p[:, 3])
        dP[:, 0, 3], dP[:, 1, 4], dP[:, 2, 5] = z, z, z * np.exp(x[5])
        return projection_jacobian(K, P) @ dP

    x = np.zeros(6)
    p, P, r, grad = evaluate(x)
    cost, w = _cauchy(r * r, s2)
    lam, evals = damping, 1
    while evals < iters:
        A = pose_jacobian(x, p, P)  # (N, 2, 6)
        wg = grad * w[..., None]  # (N, C, 2)
        M = wg.transpose(0, 2, 1) @ grad  # (N, 2, 2): sum over channels of w g g^T
        v = np.einsum("nci,nc->ni", wg, r)  # (N, 2): sum over channels of w r g
        H = np.einsum("nia,nib->ab", A, M @ A)
        g = np.einsum("nia,ni->a", A, v)
        step = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-9), -g)
        x_new = x + step
        p_new, P_new, r_new, grad_new = evaluate(x_new)
        evals += 1
        cost_new, w_new = _cauchy(r_new * r_new, s2)
        if cost_new < cost:
            x, p, P, r, grad, cost, w = x_new, p_new, P_new, r_new, grad_new, cost_new, w_new
            lam = max(lam / 3.0, 1e-7)
            if np.abs(step).max() < 1e-6:
                break
        else:
            lam *= 4.0
            if lam > 1e4:
                break
    return p
