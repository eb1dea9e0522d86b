"""Training objects: the asset meshes (HOPE, YCB), procedural objects, and the object split.

Object ids are strings:

* `hope:obj_0000NN` — `assets/meshes/hope/obj_0000NN.ply` (+ .jpg texture), mm;
* `ycb:<name>` — `assets/meshes/ycb/<name>/textured.obj` (+ mtl/jpg atlas), metres;
* `proc:<seed>` — a procedural object, fully determined by its integer seed;
* `ply:<path>` / `obj:<path>` — any other mesh file (vertex-coloured PLY, OBJ).

`splits.json` (next to this file) assigns every asset mesh and a range of
procedural seeds to exactly one of `train` / `val`, plus the background
photos; the evaluation objects (LINEMOD-Occluded) are excluded from both.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from service.geometry import ObjectFrame

from .appearance import apply_appearance, solid_texture, to_uint8, vertex_color_field
from .mesh import Mesh, normalise
from .photos import ASSETS, PhotoBank
from .shapes import FAMILIES, FAMILY_WEIGHTS

MESH_DIR = ASSETS / "meshes"
SPLITS_FILE = Path(__file__).with_name("splits.json")
_PROC_KEY = 0x5EED0B


@dataclass
class SynthObject:
    """A normalised object: mesh in the unit sphere (centre 0, diameter 2), up axis known."""
    id: str
    mesh: Mesh
    meta: dict = field(default_factory=dict)

    @property
    def frame(self) -> ObjectFrame:
        """The object's frame in its source units (centre, diameter, up)."""
        return self.mesh.frame

    @property
    def up(self) -> np.ndarray:
        return self.mesh.frame.up


@lru_cache(maxsize=1)
def load_splits(path: str | Path = SPLITS_FILE) -> dict:
    return json.loads(Path(path).read_text())


def mesh_ids(dataset: str) -> list[str]:
    """All asset mesh ids of one dataset present on disk ('hope' or 'ycb')."""
    if dataset == "hope":
        return sorted(f"hope:{p.stem}" for p in (MESH_DIR / "hope").glob("obj_*.ply"))
    if dataset == "ycb":
        return sorted(f"ycb:{p.parent.name}" for p in (MESH_DIR / "ycb").glob("*/textured.obj"))
    raise ValueError(dataset)


def split_objects(split: str) -> dict:
    """{'meshes': [ids], 'procedural': (start, stop), 'backgrounds': [prefixes]} of a split."""
    s = load_splits()[split]
    meshes = [f"hope:{m}" for m in s["hope"]] + [f"ycb:{m}" for m in s["ycb"]]
    return {"meshes": meshes, "procedural": tuple(s["procedural_seeds"]),
            "backgrounds": list(s["backgrounds"])}


def load_mesh_object(object_id: str) -> SynthObject:
    from .loaders import load_obj, load_ply

    kind, name = object_id.split(":", 1)
    if kind == "hope":
        mesh = load_ply(MESH_DIR / "hope" / f"{name}.ply", units="mm")
    elif kind == "ycb":
        mesh = load_obj(MESH_DIR / "ycb" / name / "textured.obj", units="m")
    elif kind == "ply":
        mesh = load_ply(name)
    elif kind == "obj":
        mesh = load_obj(name)
    else:
        raise ValueError(f"unknown mesh id {object_id}")
    if not mesh.textured and mesh.colors is None:
        mesh.colors = np.full((len(mesh.vertices), 3), 0.7, np.float32)
    # HOPE and YCB canonical frames both stand objects on +z
    return SynthObject(object_id, normalise(mesh, up=(0.0, 0.0, 1.0)),
                       {"family": kind, "style": "asset"})


def procedural_object(seed: int, photos: PhotoBank | None = None, *,
                      plain_prob: float = 0.4, family: str | None = None) -> SynthObject:
    """A procedural shape with procedural appearance, determined by `seed` (and the photo bank)."""
    rng = np.random.default_rng([_PROC_KEY, int(seed)])
    names = list(FAMILY_WEIGHTS)
    p = np.array([FAMILY_WEIGHTS[n] for n in names])
    family = family or str(rng.choice(names, p=p / p.sum()))
    n_parts = 0
    if family == "union":
        n_parts = int(rng.integers(2, 6))
        mesh = FAMILIES[family](rng, n_parts)
    else:
        mesh = FAMILIES[family](rng)
    mesh, style = apply_appearance(rng, mesh, photos, plain_prob=plain_prob, n_parts=n_parts)
    mesh.name = f"proc_{seed}_{family}"
    return SynthObject(f"proc:{seed}", normalise(mesh, up=(0.0, 0.0, 1.0)),
                       {"family": family, "style": style})


def recolor(obj: SynthObject, rng: np.random.Generator) -> SynthObject:
    """The same shape made plain (one colour or a faint vertex-colour field): low texture."""
    m = obj.mesh
    if m.uv is not None and rng.random() < 0.6:
        mesh = m.copy_with(texture=to_uint8(solid_texture(rng)), colors=None)
    else:
        mesh = m.copy_with(texture=None, uv=None, colors=vertex_color_field(rng, m.vertices))
    return SynthObject(obj.id, mesh, {**obj.meta, "style": "recolored"})


class ObjectLibrary:
    """Objects of one split with an LRU cache of loaded/generated objects (per process)."""

    def __init__(self, split: str = "train", *, mesh_prob: float = 0.35, plain_prob: float = 0.4,
                 cache_size: int = 24) -> None:
        self.split = split
        info = split_objects(split)
        self.meshes = info["meshes"]
        self.proc_range = info["procedural"]
        self.photos = PhotoBank.from_prefixes(info["backgrounds"])
        self.mesh_prob = mesh_prob
        self.plain_prob = plain_prob
        self._cache: OrderedDict[str, SynthObject] = OrderedDict()
        self.cache_size = cache_size

    def sample_id(self, rng: np.random.Generator) -> str:
        if self.meshes and rng.random() < self.mesh_prob:
            return str(self.meshes[int(rng.integers(len(self.meshes)))])
        return f"proc:{int(rng.integers(*self.proc_range))}"

    def get(self, object_id: str) -> SynthObject:
        obj = self._cache.get(object_id)
        if obj is not None:
            self._cache.move_to_end(object_id)
            return obj
        if object_id.startswith("proc:"):
            seed = int(object_id.split(":", 1)[1])
            if not self.proc_range[0] <= seed < self.proc_range[1]:
                raise ValueError(f"{object_id} is not in the {self.split} split")
            obj = procedural_object(seed, self.photos, plain_prob=self.plain_prob)
        else:
            if object_id not in self.meshes and object_id.split(":")[0] in ("hope", "ycb"):
                raise ValueError(f"{object_id} is not in the {self.split} split")
            obj = load_mesh_object(object_id)
        self._cache[object_id] = obj
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return obj
