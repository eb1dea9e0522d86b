"""Gallery PNGs of generated samples with their ground truth drawn (docs/gallery_*.png).

    python -m model_export.synth.gallery [--out docs] [--seed 0]

Detector: canvas with the target's box (green), visible box (yellow), centre (red cross),
detector-scale circle (cyan, diameter = scale·0.95·128), object axes (x red, y green, z blue),
distractor boxes (grey), and the first support crops below.
Selector: query crop | nearest support crop | that support crop turned by the gt angle
(`CropWarp.rotated`, should match the query's orientation) with axes on each.
Refiner: query crop with the true pose (green cube + axes) and the perturbed start pose (red),
then the aligned nearest support crops.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from service.geometry import CROP_FILL, CROP_SIZE, CropWarp, project_points

from .samples import SynthConfig, make_generator

_AXES = np.array([[0, 0, 0], [0.6, 0, 0], [0, 0.6, 0], [0, 0, 0.6]], float)
_CUBE = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
_EDGES = [(0, 1), (0, 2), (0, 4), (1, 3), (1, 5), (2, 3), (2, 6), (3, 7), (4, 5), (4, 6),
          (5, 7), (6, 7)]


def _pt(p, s=1.0):
    return (int(round(p[0] * s)), int(round(p[1] * s)))


def draw_axes(img, K, pose, scale=1.0, thickness=2):
    p = project_points(K, pose, _AXES)
    for k, col in ((1, (255, 40, 40)), (2, (40, 220, 40)), (3, (60, 110, 255))):
        cv2.line(img, _pt(p[0], scale), _pt(p[k], scale), col, thickness, cv2.LINE_AA)


def draw_cube(img, K, pose, color, scale=1.0):
    p = project_points(K, pose, _CUBE)
    for a, b in _EDGES:
        cv2.line(img, _pt(p[a], scale), _pt(p[b], scale), color, 1, cv2.LINE_AA)


def _label(img, text, org=(4, 14), scale=0.4):
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1,
                cv2.LINE_AA)


def detector_tile(s, n_support: int = 8) -> np.ndarray:
    img = s.image.copy()
    for b in s.distractor_boxes[:s.n_distractors]:
        cv2.rectangle(img, _pt(b[:2]), _pt(b[2:]), (170, 170, 170), 1, cv2.LINE_AA)
    cv2.rectangle(img, _pt(s.box[:2]), _pt(s.box[2:]), (40, 230, 40), 2, cv2.LINE_AA)
    if s.box_visible[0] >= 0:
        cv2.rectangle(img, _pt(s.box_visible[:2]), _pt(s.box_visible[2:]), (250, 230, 40), 1)
    r = s.scale * CROP_FILL * CROP_SIZE / 2
    cv2.circle(img, _pt(s.center), int(round(r)), (40, 230, 230), 1, cv2.LINE_AA)
    draw_axes(img, s.K, s.pose)
    c = _pt(s.center)
    cv2.drawMarker(img, c, (255, 30, 30), cv2.MARKER_CROSS, 14, 2)
    _label(img, f"scale {s.scale:.2f}  visible {s.visib_fract:.0%}", (6, 18), 0.5)
    W = img.shape[1]
    k = W // n_support
    strip = np.concatenate([cv2.resize(x, (k, k), interpolation=cv2.INTER_AREA)
                            for x in s.support.images[:n_support]], 1)
    strip = np.pad(strip, ((0, 0), (0, W - strip.shape[1]), (0, 0)))
    return np.concatenate([img, strip], 0)


def selector_row(s, zoom: int = 2) -> np.ndarray:
    q = s.query.copy()
    vi = s.view_index
    sup = s.support.images[vi].copy()
    flat = CropWarp(np.eye(3), s.support.K[vi], np.eye(3), CROP_SIZE)
    turned_w = flat.rotated(s.angle)
    turned = turned_w.warp(s.support.images[vi])
    tiles = []
    for img, K, P in ((q, s.query_K, s.query_pose), (sup, s.support.K[vi], s.support.poses[vi]),
                      (turned, turned_w.K, turned_w.pose_to_crop(s.support.poses[vi]))):
        big = cv2.resize(img, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_LINEAR)
        K2 = np.diag([zoom, zoom, 1.0]) @ K
        draw_axes(big, K2, P)
        tiles.append(big)
    _label(tiles[0], f"query  rot {np.degrees(s.crop_rotation):+.0f}")
    _label(tiles[1], f"view {vi}  cos {s.view_cos[vi]:.2f}")
    _label(tiles[2], f"turned {np.degrees(s.angle):+.0f} deg")
    sep = np.full((tiles[0].shape[0], 4, 3), 255, np.uint8)
    return np.concatenate([tiles[0], sep, tiles[1], sep, tiles[2]], 1)


def refiner_row(s, zoom: int = 2) -> np.ndarray:
    big = cv2.resize(s.query, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_LINEAR)
    K2 = np.diag([zoom, zoom, 1.0]) @ s.query_K
    draw_cube(big, K2, s.pose_init, (255, 60, 60))
    draw_cube(big, K2, s.pose_gt, (60, 255, 60))
    draw_axes(big, K2, s.pose_gt)
    _label(big, f"start error {s.init_rot_err_deg:.0f} deg")
    tiles = []
    for img, K, P in zip(s.support.images, s.support.K, s.support.poses, strict=True):
        t = img.copy()
        draw_axes(t, K, P, thickness=1)
        tiles.append(t)
    per_row = (len(tiles) + 1) // 2
    blank = np.zeros_like(tiles[0])
    tiles += [blank] * (2 * per_row - len(tiles))
    right = np.concatenate([np.concatenate(tiles[:per_row], 1),
                            np.concatenate(tiles[per_row:], 1)], 0)
    sep = np.full((big.shape[0], 4, 3), 255, np.uint8)
    return np.concatenate([big, sep, right], 1)


def _grid(rows, pad=6):
    w = max(r.shape[1] for r in rows)
    out = []
    for r in rows:
        r = np.pad(r, ((0, pad), (0, w - r.shape[1]), (0, 0)), constant_values=255)
        out.append(r)
    return np.concatenate(out, 0)


def _save(path: Path, rgb: np.ndarray) -> None:
    cv2.imwrite(str(path), rgb[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])


def make_galleries(out_dir: str | Path = "docs", seed: int = 0, config: SynthConfig | None = None):
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = config or SynthConfig()
    gs = cfg.group_size
    det = make_generator("detector", seed, cfg)
    tiles = [detector_tile(det(i * gs + 1)) for i in range(6)]
    tiles = [cv2.resize(t, None, fx=0.75, fy=0.75, interpolation=cv2.INTER_AREA) for t in tiles]
    rows = [np.concatenate([tiles[i], np.full((tiles[i].shape[0], 6, 3), 255, np.uint8),
                            tiles[i + 1], np.full((tiles[i].shape[0], 6, 3), 255, np.uint8),
                            tiles[i + 2]], 1) for i in (0, 3)]
    paths = {"detector": out / "gallery_detector.png"}
    _save(paths["detector"], _grid(rows))
    sel = make_generator("selector", seed, cfg)
    rows = [selector_row(sel(i * gs + 2)) for i in range(8)]
    pairs = [np.concatenate([a, np.full((a.shape[0], 12, 3), 255, np.uint8), b], 1)
             for a, b in zip(rows[0::2], rows[1::2], strict=True)]
    paths["selector"] = out / "gallery_selector.png"
    _save(paths["selector"], _grid(pairs))
    ref = make_generator("refiner", seed, cfg)
    rows = [refiner_row(ref(i * gs + 3)) for i in range(5)]
    paths["refiner"] = out / "gallery_refiner.png"
    _save(paths["refiner"], _grid(rows))
    return paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    for k, p in make_galleries(a.out, a.seed).items():
        print(k, p)


if __name__ == "__main__":
    main()
