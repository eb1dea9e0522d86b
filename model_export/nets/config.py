"""Network configuration: every size, bin count and range is a value here, not a constant in code.

`PAPER` follows design §4-§5 (volumes 16³/32³/64³, 16/8/4 bins); `CPU` is the
lighter profile trained and served on two CPU cores.  A profile is plain data
and is written into checkpoints and the ONNX manifest.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class FeatureConfig:
    """Shared feature extractor: frozen EfficientNet-Lite0 trunk + trainable FPN."""

    channels: tuple[int, int, int] = (64, 32, 16)  # at strides 8, 4, 2
    # a second stride-8 top-down path of the selector's own (`FeatureExtractor.retrieval_map`),
    # trained for view retrieval while the shared FPN that the detector and refiner read stays
    # fixed; older checkpoints load with False (the selector reads the shared f8)
    retrieval: bool = False
    # a last output: the frozen trunk's own stride-16 map (112 channels), which the service
    # fuses with the selector to rank support views (`service.cascade.retrieval`); it adds
    # no weights, so a trained checkpoint can be exported with it (`export --trunk16`)
    trunk16: bool = False
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD


@dataclass(frozen=True)
class DetectorConfig:
    kernel_sizes: tuple[int, ...] = (3, 5, 7, 11, 15)  # support-kernel widths, stride-8 cells
    hidden: int = 64
    max_side: int = 320  # query long side after resizing (multiple of 32)
    num_supports: int = 16  # first N of the FPS order used as kernels
    # a residual conv block of the detector's own on the f8 features before matching;
    # checkpoints written before it existed load with False
    adapter: bool = True
    # one more head input: the query's colour map under the support colour model
    # (`service.colour`, averaged per stride-8 cell); older checkpoints load with False
    colour: bool = True


@dataclass(frozen=True)
class SelectorConfig:
    rotations_deg: tuple[float, ...] = (-90.0, -45.0, 0.0, 45.0, 90.0)
    dim: int = 128
    heads: int = 4
    layers: int = 2


@dataclass(frozen=True)
class RefinerConfig:
    volume_sizes: tuple[int, ...] = (16, 32, 64)
    bins: tuple[int, ...] = (16, 8, 4)
    num_supports: int = 6
    # stage-1 half ranges: rotation (rad), centre offset (half-crop units), log2 scale
    range_rot: float = 0.5236
    range_offset: float = 0.25
    range_scale: float = 0.3
    anneal: float = 0.5  # r_{s+1} = anneal * r_s
    head: str = "bins"  # "bins" or "regression"
    # two extra volume channels: cosine of the query feature with the support mean and the
    # mean of its cosines with each support (the matching cost the 3D CNN must otherwise build
    # from the concatenation); checkpoints written before it existed load with False
    similarity: bool = True
    # per stage, the edge of the cube compared with the query under each rotation-bin
    # hypothesis (0 or absent: no matching); the match scores add to the rotation logits
    match_sizes: tuple[int, ...] = (8, 8, 8)
    # also score the offset and scale bins by matching: the match cube's object points read
    # in the query where the pose moved by each bin would show them, against the supports
    match_translation: bool = False
    stage_weights: tuple[float, ...] = (1.0, 1.0, 1.0)
    ce_weight: float = 0.1

    @property
    def stages(self) -> int:
        return len(self.volume_sizes)

    def ranges(self, stage: int) -> tuple[float, ...]:
        f = self.anneal**stage
        r, o, s = self.range_rot * f, self.range_offset * f, self.range_scale * f
        return (r, r, r, o, o, s)


@dataclass(frozen=True)
class ModelConfig:
    name: str = "paper"
    feature: FeatureConfig = field(default_factory=FeatureConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    selector: SelectorConfig = field(default_factory=SelectorConfig)
    refiner: RefinerConfig = field(default_factory=RefinerConfig)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> ModelConfig:
        def tup(x):
            return {k: tuple(v) if isinstance(v, list) else v for k, v in x.items()}

        return ModelConfig(
            name=d["name"],
            feature=FeatureConfig(**tup(d["feature"])),
            detector=DetectorConfig(**{"adapter": False, "colour": False,
                                       **tup(d["detector"])}),
            selector=SelectorConfig(**tup(d["selector"])),
            refiner=RefinerConfig(**{"similarity": False, "match_sizes": (),
                                     "match_translation": False,
                                     **tup(d["refiner"])}),
        )


PAPER = ModelConfig()
CPU = ModelConfig(
    name="cpu",
    refiner=RefinerConfig(volume_sizes=(8, 16, 32), bins=(16, 8, 4), match_sizes=(6, 8, 8)),
)
PROFILES = {"paper": PAPER, "cpu": CPU}
