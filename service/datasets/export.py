"""Write a BOP object's support set as a support-set folder (the upload format), plus queries.

    python -m service.datasets.export --root ../shared/data/lmo --scene 2 --object 1 \
        --shots 16 --out ape_support

The folder holds `manifest.json` and the original image files; `queries.json`
beside it lists other frames with their K and ground-truth pose, for trying
the service by hand and for client examples.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from .bop import prepare_task, support_manifest


def export_bop_support(root, scene: int, obj_id: int, shots: int, out: str | Path,
                       object_id: str | None = None, queries: int = 5) -> Path:
    task = prepare_task(root, scene, obj_id, shots)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    manifest = support_manifest(task.obj, task.support_annotations, object_id)
    for a in task.support_annotations:
        shutil.copyfile(a.image_path, out / a.name)
    (out / "manifest.json").write_text(manifest.model_dump_json(indent=1, exclude_none=True))
    well_visible = [a for a in task.queries if a.visib_fract >= 0.9][:queries]
    (out.parent / f"{out.name}_queries.json").write_text(json.dumps([
        {"image": str(a.image_path.resolve()), "K": a.K.tolist(), "pose_gt": a.pose.tolist()}
        for a in well_visible], indent=1))
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", required=True)
    ap.add_argument("--scene", type=int, default=2)
    ap.add_argument("--object", type=int, required=True)
    ap.add_argument("--shots", type=int, default=16)
    ap.add_argument("--out", required=True)
    ap.add_argument("--id", default=None, help="object id in the manifest")
    a = ap.parse_args(argv)
    path = export_bop_support(a.root, a.scene, a.object, a.shots, a.out, a.id)
    print(path)


if __name__ == "__main__":
    main()
