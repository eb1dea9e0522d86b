"""The Cas6D cascade, orchestrated in NumPy between stage runners (onnxruntime or torch)."""

from .config import CascadeConfig
from .pipeline import CascadePipeline
from .prepare import PreparedSupport, prepare_support
from .runners import StageRunners

__all__ = ["CascadeConfig", "CascadePipeline", "PreparedSupport", "StageRunners",
           "prepare_support"]
