"""Onboarding without known poses: a posed manifest from an unposed upload.

`build_posed_manifest` takes an unposed `Manifest` and its decoded images and returns the
manifest a posed upload would have sent: every registered view's pose, the object frame,
the units and the extent (`build`).  The poses come from structure from motion
(`service.sfm`, the `onboarding` extra); `frame` sets the object frame of a
reconstruction and `extent` estimates the object's box from its points.
"""

from .build import BuildFailed, BuildResult, build_posed_manifest

__all__ = ["BuildFailed", "BuildResult", "build_posed_manifest"]
