"""The Cas6D networks: shared features, detector, selector and cascade refiner."""

from .model import Cas6D

__all__ = ["Cas6D"]
