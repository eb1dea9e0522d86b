"""Cas6D few-shot 6DoF pose service: runtime package (no torch)."""

__version__ = "0.1.0"
