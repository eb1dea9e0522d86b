"""Synthetic training data for Cas6D (issue #3): objects, CPU renderer, scenes, sample generators.

Main entry points::

    from model_export.synth import make_generator, SynthConfig
    gen = make_generator("detector", seed=0, config=SynthConfig(split="train"))
    sample = gen(17)                       # DetectorSample, deterministic in (seed, 17)
    arrays = to_arrays(sample)             # flat dict of numpy arrays

    from model_export.synth.dataset import make_torch_dataset   # needs torch, imported lazily
    ds = make_torch_dataset("refiner", seed=0, stop=100_000)

Lower levels: `loaders` (PLY/OBJ), `shapes` + `appearance` (procedural objects), `objects`
(object ids, splits, `ObjectLibrary`), `render` + `raster` (numba z-buffer renderer), `scene`
(placement, clutter), `views` (support sets), `augment` (lights, compositing, camera effects).
See docs/synth.md.
"""

from .mesh import Material, Mesh, normalise
from .objects import ObjectLibrary, SynthObject, load_mesh_object, procedural_object
from .render import Instance, Lights, Render, render
from .samples import (
    MODULES,
    DetectorSample,
    RefinerSample,
    SelectorSample,
    SupportCrops,
    SynthConfig,
    from_arrays,
    make_generator,
    to_arrays,
)
from .views import SupportData, inplane_angle, make_support

__all__ = [
    "MODULES", "DetectorSample", "Instance", "Lights", "Material", "Mesh", "ObjectLibrary",
    "RefinerSample", "Render", "SelectorSample", "SupportCrops", "SupportData", "SynthConfig",
    "SynthObject", "from_arrays", "inplane_angle", "load_mesh_object", "make_generator",
    "make_support", "normalise", "procedural_object", "render", "to_arrays",
]
