"""The model manifest that ships beside the exported ONNX stages.

The service refuses a manifest whose format or version it does not know, and
a stage file whose sha256 differs from the manifest, with a message that says
which.  Everything the runtime must agree on with training (normalisation,
crop size, bins, ranges, volume sizes, rotations) is read from here.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

MODEL_DIR = Path(__file__).resolve().parents[1] / "models"  # the shipped export
FORMAT = "cas6d-onnx"
FORMAT_VERSION = 1
STAGES = ("features", "detector", "selector")


class ManifestError(ValueError):
    pass


def model_dir() -> Path:
    """The model directory the service runs: $CAS6D_MODEL_DIR, or the shipped one."""
    return Path(os.environ.get("CAS6D_MODEL_DIR", MODEL_DIR))


@dataclass(frozen=True)
class ModelManifest:
    root: Path
    data: dict

    @property
    def model_version(self) -> str:
        return str(self.data.get("model_version", "unknown"))

    @property
    def refiner_sizes(self) -> tuple[int, ...]:
        return tuple(self.data["config"]["refiner"]["volume_sizes"])

    @property
    def refiner_match(self):
        """Per stage `config.Matching` or None (`config.refiner_matching`)."""
        from .config import refiner_matching

        return refiner_matching(self.data["config"]["refiner"])

    @property
    def rotations_deg(self) -> tuple[float, ...]:
        return tuple(self.data["config"]["selector"]["rotations_deg"])

    @property
    def crop_size(self) -> int:
        return int(self.data["crop_size"])

    def stage_path(self, name: str) -> Path:
        try:
            return self.root / self.data["files"][name]["path"]
        except KeyError as exc:
            raise ManifestError(f"model manifest has no stage {name!r}") from exc

    def refiner_stage_names(self) -> list[str]:
        return [f"refiner_stage{s + 1}" for s in range(len(self.refiner_sizes))]


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_manifest(model_dir: str | Path, verify: bool = True) -> ModelManifest:
    root = Path(model_dir)
    path = root / "manifest.json"
    if not path.is_file():
        raise ManifestError(f"no model manifest at {path}")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ManifestError(f"model manifest {path} is not valid JSON: {exc}") from exc
    if data.get("format") != FORMAT:
        raise ManifestError(f"model manifest format {data.get('format')!r} is not {FORMAT!r}")
    if data.get("format_version") != FORMAT_VERSION:
        raise ManifestError(f"model manifest version {data.get('format_version')!r} is not "
                            f"supported (this service reads version {FORMAT_VERSION})")
    m = ModelManifest(root, data)
    for name in (*STAGES, *m.refiner_stage_names()):
        p = m.stage_path(name)
        if not p.is_file():
            raise ManifestError(f"model stage file missing: {p}")
        if verify and sha256(p) != data["files"][name]["sha256"]:
            raise ManifestError(f"model stage {name} does not match its sha256 in the manifest")
    return m
