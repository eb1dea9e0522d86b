"""Camera poses for unposed photos of one object (structure from motion).

`estimate_poses` takes RGB views with known intrinsics and returns each registered
view's object -> camera pose in an SfM frame (arbitrary origin, axes and scale) and
the reconstruction's 3D points:

1. `features`: XFeat keypoints and descriptors (the shipped ONNX graph).
2. `matching`: mutual nearest neighbours for every pair of views.
3. `mapping`: COLMAP's calibrated two-view verification and incremental mapping
   (pycolmap) on a database of those features and matches, intrinsics held fixed.

`align` fits the similarity that maps one set of camera centres onto another
(Umeyama) and compares aligned poses; `evaluate` measures the whole on posed captures
with their poses removed.  Needs the `onboarding` extra (pycolmap).
"""

from .align import Similarity, aligned_pose_errors, umeyama
from .mapping import SfmOptions, SfmResult, SfmView, estimate_poses

__all__ = ["Similarity", "SfmOptions", "SfmResult", "SfmView", "aligned_pose_errors",
           "estimate_poses", "umeyama"]
