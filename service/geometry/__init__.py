"""One geometry core for the service and the training side (NumPy/OpenCV only)."""

from .crops import (CROP_FILL, CROP_SIZE, CropWarp, apparent_scale, crop_intrinsics,
                    focal_along_ray, look_at_rotation, object_crop, ray_crop)
from .initial_pose import initial_pose
from .normalisation import ObjectFrame, camera_centers, estimate_up
from .poses import (camera_center, compose, invert, make_pose, pixel_ray, project, project_points,
                    rigid_to_similarity, similarity_to_rigid, to_homogeneous, transform_points)
from .rotations import (axis_angle_to_matrix, is_rotation, matrix_to_axis_angle, matrix_to_quat,
                        project_to_so3, quat_to_matrix, random_rotation, rot_x, rot_y, rot_z,
                        rotation_angle)
from .sampling import farthest_point_sampling
from .views import look_at_pose

__all__ = [
    "CROP_FILL", "CROP_SIZE", "CropWarp", "ObjectFrame", "apparent_scale", "axis_angle_to_matrix",
    "camera_center", "camera_centers", "compose", "crop_intrinsics", "estimate_up",
    "farthest_point_sampling", "focal_along_ray", "initial_pose", "invert", "is_rotation",
    "look_at_pose", "look_at_rotation", "make_pose", "matrix_to_axis_angle", "matrix_to_quat",
    "object_crop", "pixel_ray", "project", "project_points", "project_to_so3", "quat_to_matrix",
    "random_rotation", "ray_crop", "rigid_to_similarity", "rot_x", "rot_y", "rot_z",
    "rotation_angle", "similarity_to_rigid", "to_homogeneous", "transform_points",
]
