"""Capture: the Camera / Pose / View / Capture data model, geometry, and COLMAP I/O."""
from .camera import CAMERA_MODELS, Camera
from .colmap import Points3D, SparseModel, from_pycolmap, read_model, to_pycolmap, write_model
from .files import CaptureError
from .geometry import (depth_points, depth_to_points, gl_projection, normals_from_depth, project_points, reproject_depth,
                       reprojection_residuals,
                       sample_bilinear)
from .model import ARRAY_KINDS, Capture, View, artifact_path, read_capture, write_capture
from .pose import Pose, rotation_angle_deg

__all__ = [
    "CAMERA_MODELS", "Camera", "Capture", "CaptureError", "Points3D", "Pose", "SparseModel", "View",
    "ARRAY_KINDS", "artifact_path", "depth_points", "depth_to_points", "from_pycolmap", "gl_projection", "normals_from_depth",
    "project_points", "read_capture", "read_model", "reproject_depth", "reprojection_residuals", "rotation_angle_deg", "sample_bilinear",
    "to_pycolmap", "write_capture", "write_model",
]
