"""A complete session with the pose service over HTTP (httpx): upload, query, overlay, clean up.

    python examples/client.py --url http://127.0.0.1:8000 --support ape_support \
        --queries ape_support_queries.json

`ape_support/` and the queries file come from `python -m service.datasets.export`.
"""

from __future__ import annotations

import argparse
import base64
import json
from pathlib import Path

import httpx
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--support", type=Path, required=True)
    ap.add_argument("--queries", type=Path, required=True)
    ap.add_argument("--overlay", type=Path, default=Path("overlay.png"))
    a = ap.parse_args()
    manifest = json.loads((a.support / "manifest.json").read_text())
    with httpx.Client(base_url=a.url, timeout=120) as c:
        files = [("images", (v["image"], (a.support / v["image"]).read_bytes(), "image/jpeg"))
                 for v in manifest["views"]]
        r = c.post("/objects", params={"replace": "true"},
                   data={"manifest": json.dumps(manifest)}, files=files)
        r.raise_for_status()
        print("uploaded", r.json()["id"], r.json()["num_views"], "views")
        for i, q in enumerate(json.loads(a.queries.read_text())):
            r = c.post(f"/objects/{manifest['id']}/pose",
                       files={"image": ("query.jpg", Path(q["image"]).read_bytes(), "image/jpeg")},
                       data={"camera": json.dumps({"K": q["K"]}),
                             "options": json.dumps({"top_k": 3, "overlay": i == 0})})
            r.raise_for_status()
            body = r.json()
            if body.get("overlay_png"):
                a.overlay.write_bytes(base64.b64decode(body["overlay_png"]))
            if body["found"]:
                t, t_gt = np.array(body["pose"]["t"]), np.array(q["pose_gt"])[:, 3]
                print(f"{Path(q['image']).name}: score {body['score']:.2f}, "
                      f"t error {np.linalg.norm(t - t_gt):.1f} {body['units']}, "
                      f"{body['timing_ms']['total']:.0f} ms")
            else:
                print(f"{Path(q['image']).name}: not found")
        print(c.get("/version").json())
        c.delete(f"/objects/{manifest['id']}").raise_for_status()


if __name__ == "__main__":
    main()
