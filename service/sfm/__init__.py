"""Camera poses for unposed photos of one object (structure from motion).

`estimate_poses` takes RGB views with known intrinsics and returns each registered
view's object -> camera pose in an SfM frame (arbitrary origin, axes and scale) and
the reconstruction's 3D points:

1. `features`: XFeat keypoints and descriptors (the shipped ONNX graph).
2. `matching`: the pairs to match, each view's nearest by mutual-nearest-neighbour count.
3. `verify`: LighterGlue matches (`lighterglue`, the shipped ONNX graph) and COLMAP's
   calibrated two-view verification; a pair needs confident inliers.
4. `mapping`: COLMAP's incremental mapping (pycolmap) on those features and pairs,
   intrinsics held fixed, grown from each view's strongest pairs through the pairs each
   model supports (`selection`, `consistency`).

`align` fits the similarity that maps one set of camera centres onto another
(Umeyama) and compares aligned poses; `evaluate` measures the whole on posed captures
with their poses removed, and `queries` compares pose queries on left-out views with
recovered and given support poses.  Needs the `onboarding` extra (pycolmap).
"""

from .align import Similarity, aligned_pose_errors, umeyama
from .mapping import SfmOptions, SfmResult, SfmView, estimate_poses

__all__ = ["Similarity", "SfmOptions", "SfmResult", "SfmView", "aligned_pose_errors",
           "estimate_poses", "umeyama"]
