"""Dataset readers for evaluation: BOP (`bop`), DTU MVS (`dtu`) and PLY meshes (`ply`).

Ground-truth meshes are read for metrics only; estimators see just the support set.
"""

from . import bop, dtu, ply
from .ply import PlyMesh, read_ply

__all__ = ["PlyMesh", "bop", "dtu", "ply", "read_ply"]
