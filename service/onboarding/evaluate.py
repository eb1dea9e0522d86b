"""Measure onboarding without poses over HTTP on a posed capture with its poses removed.

    python -m service.onboarding.evaluate --dataset dtu --root ../shared/data/dtu_scan24
    python -m service.onboarding.evaluate --root ../shared/data/captures/mold_gold_cape

It starts a server (`python -m service serve`, default estimator unless `--estimator`) on a
temporary store and uploads the first `--views` views of the support split's farthest-point
order twice: with their poses (201) and without (202, the build job).  While the build runs
it polls `GET /objects/{id}` and `/healthz` every `--poll` seconds (the stages seen, the
slowest health answer).  Then it aligns the built poses to the given ones (similarity of
the camera centres), and sends `--queries` other views (spread over the rest) to both
objects: the built object's answers are mapped into the given frame by that similarity
and both are compared with the given poses.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from ..geometry import rotation_angle
from ..loadtest import Replica
from ..sfm.align import aligned_pose_errors, ring_radius


def _views(dataset: str, root: str, count: int, queries: int):
    from ..datasets import dtu, folder

    if dataset == "dtu":
        scene = dtu.load_scene(root)
        support, rest = dtu.split_support_queries(scene, count)
        manifest = dtu.support_manifest(scene, support, "posed")
    else:
        cap = folder.load(root)
        support, rest = folder.split_support_queries(cap, count)
        by_name = {v.image: v for v in cap.manifest.views}
        manifest = cap.manifest.model_copy(update={"id": "posed", "views": [
            by_name[s.name] for s in support]})
    step = max(1, len(rest) // queries)
    return support, rest[::step][:queries], manifest.model_dump(mode="json", exclude_none=True)


def _post(c, manifest: dict, images: dict[str, bytes]):
    return c.post("/objects", data={"manifest": json.dumps(manifest)},
                  files=[("images", (n, b, "image/jpeg")) for n, b in images.items()])


def _query(c, oid: str, view) -> np.ndarray | None:
    r = c.post(f"/objects/{oid}/pose", data={"camera": json.dumps({"K": view.K.tolist()})},
               files={"image": (view.name, view.image_path.read_bytes(), "image/jpeg")})
    r.raise_for_status()
    pose = r.json()["pose"]
    return None if pose is None else np.asarray(pose["matrix"], float)[:3]


def run(a: argparse.Namespace) -> dict:
    import httpx  # a test dependency (dev extra), not the runtime's

    support, queries, posed = _views(a.dataset, a.root, a.views, a.queries)
    images = {v.name: v.image_path.read_bytes() for v in support}
    unposed = {"id": "unposed", "views": [{"image": v["image"], "K": v["K"]}
                                          for v in posed["views"]]}
    env = {"CAS6D_THREADS": "2"}
    if a.estimator:
        env["CAS6D_ESTIMATOR"] = a.estimator
    with tempfile.TemporaryDirectory(prefix="cas6d-onboarding-") as tmp:
        server = Replica(str(Path(tmp) / "store"), env, Path(tmp))
        try:
            server.wait_ready()
            with httpx.Client(base_url=server.url, timeout=600.0) as c:
                assert _post(c, posed, images).status_code == 201
                t0 = time.perf_counter()
                r = _post(c, unposed, images)
                assert r.status_code == 202, r.text
                stages, slowest, polls = [], 0.0, 0
                while True:
                    t = time.perf_counter()
                    c.get("/healthz").raise_for_status()
                    slowest = max(slowest, time.perf_counter() - t)
                    info = c.get("/objects/unposed").json()
                    polls += 1
                    if not stages or stages[-1][0] != info["build"]["stage"]:
                        stages.append((info["build"]["stage"],
                                       round(time.perf_counter() - t0, 1)))
                    if info["status"] != "building":
                        break
                    time.sleep(a.poll)
                wall = time.perf_counter() - t0
                out = {"dataset": a.dataset, "views": a.views, "status": info["status"],
                       "build": info["build"], "wall_s": round(wall, 1),
                       "stages_at_s": stages, "polls": polls,
                       "slowest_healthz_ms": round(1000 * slowest, 1)}
                if info["status"] != "ready":
                    return out
                built = c.get("/objects/unposed/manifest").json()
                given = {v.name: v.pose for v in support}
                est = [np.asarray(v["pose"], float) for v in built["views"]]
                ref = [given[v["image"]] for v in built["views"]]
                err = aligned_pose_errors(est, ref)
                radius = ring_radius(ref)
                out.update(registered_share=len(est) / len(support),
                           median_rotation_deg=float(np.median(err.rotation_deg)),
                           median_centre_pct=float(100 * np.median(err.centre) / radius),
                           extent=info["extent"])
                rot_posed, rot_built = [], []
                for q in queries:
                    p = _query(c, "posed", q)
                    b = _query(c, "unposed", q)
                    rot_posed.append(np.nan if p is None else np.degrees(
                        rotation_angle(p[:, :3], q.pose[:, :3])))
                    rot_built.append(np.nan if b is None else np.degrees(rotation_angle(
                        err.similarity.apply_to_pose(b)[:, :3], q.pose[:, :3])))
                out.update(queries=len(queries),
                           query_rotation_deg_posed=[round(float(x), 2) for x in rot_posed],
                           query_rotation_deg_built=[round(float(x), 2) for x in rot_built],
                           query_median_rotation_deg_posed=float(np.nanmedian(rot_posed)),
                           query_median_rotation_deg_built=float(np.nanmedian(rot_built)))
                return out
        finally:
            server.stop()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m service.onboarding.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", choices=["folder", "dtu"], default="folder")
    p.add_argument("--root", required=True)
    p.add_argument("--views", type=int, default=32)
    p.add_argument("--queries", type=int, default=16)
    p.add_argument("--estimator", default=None, help="CAS6D_ESTIMATOR of the server")
    p.add_argument("--poll", type=float, default=0.5)
    p.add_argument("--json", type=Path)
    a = p.parse_args(argv)
    out = run(a)
    text = json.dumps(out, indent=1)
    print(text)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
