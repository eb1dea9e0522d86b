"""The default cascade's object model, drawn: its points on support photos and the point set.

    python -m model_export.object_model_gallery --object 5 --shots 32 \
        --out docs/gallery_object_model.png

Builds the sparse model of one LM-O object from its support set exactly as the service
does at upload, then draws four support photos (cropped around the object) with the model
points each one observed (green) and the other model points projected (grey), and the
point set seen from three sides in the object frame.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from service.datasets import bop
from service.estimators import build_estimator
from service.geometry import project_points

SHARED = Path(__file__).resolve().parents[2] / "shared"


def draw(est, support, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = est.model
    poses_n = support.normalised_poses()
    views = np.linspace(0, len(support.views) - 1, 4).astype(int)
    fig, axes = plt.subplots(2, 4, figsize=(13, 6.6))
    for ax, v in zip(axes[0], views, strict=True):
        view = support.views[v]
        uv = project_points(view.K, poses_n[v], m.points)
        seen = np.isin(np.arange(len(m)), m.point_of[m.view_of == v])
        lo, hi = uv[seen].min(0) if seen.any() else uv.min(0), \
            uv[seen].max(0) if seen.any() else uv.max(0)
        c, half = (lo + hi) / 2, max(30.0, float((hi - lo).max()) * 0.7)
        ax.imshow(view.image)
        ax.scatter(*uv[~seen].T, s=2, c="0.6", lw=0)
        ax.scatter(*uv[seen].T, s=3, c="lime", lw=0)
        ax.set(xlim=(c[0] - half, c[0] + half), ylim=(c[1] + half, c[1] - half),
               title=f"support view {v}: {int(seen.sum())} points seen")
        ax.axis("off")
    obs = np.bincount(m.point_of, minlength=len(m))
    for ax, (i, j, name) in zip(axes[1, :3], ((0, 1, "x-y"), (0, 2, "x-z"), (1, 2, "y-z")),
                                strict=True):
        sc = ax.scatter(m.points[:, i], m.points[:, j], s=3, c=np.minimum(obs, 8), cmap="viridis",
                        lw=0)
        ax.set_aspect("equal")
        ax.set(title=f"points, {name} (normalised frame)", xlim=(-1.1, 1.1), ylim=(-1.1, 1.1))
    fig.colorbar(sc, ax=axes[1, 2], label="views observing (capped at 8)")
    ax = axes[1, 3]
    ax.hist(obs, bins=np.arange(2, max(obs.max(), 3) + 2) - 0.5)
    ax.set(title=f"{len(m)} points: observations per point", xlabel="views", ylabel="points")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=70)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=SHARED / "data" / "lmo")
    ap.add_argument("--object", type=int, default=5)
    ap.add_argument("--shots", type=int, default=32)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    task = bop.prepare_task(args.root, 2, args.object, args.shots, limit=1)
    est = build_estimator("cascade", task.support)
    draw(est, task.support, args.out,
         f"LM-O object {args.object}, {args.shots} support views: the cascade's sparse model")
    print(f"wrote {args.out} ({len(est.model)} points)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
