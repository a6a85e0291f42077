"""Map projection: HEC panoramas along the trajectory and perspective renders for any camera."""

from app.projection.hec import (
    FACE_NAMES,
    N_FACES,
    directions_to_panorama_pixels,
    face_rotation,
    hec_forward,
    hec_inverse,
    panorama_pixels_to_directions,
)
from app.projection.intensity import apply_clahe, equalize_map_intensity
from app.projection.panorama import MapProjector, Panorama, project_hec, render_perspective
from app.projection.render import Render
from app.projection.sampling import sample_poses_by_distance

__all__ = [
    "FACE_NAMES",
    "N_FACES",
    "MapProjector",
    "Panorama",
    "Render",
    "apply_clahe",
    "directions_to_panorama_pixels",
    "equalize_map_intensity",
    "face_rotation",
    "hec_forward",
    "hec_inverse",
    "panorama_pixels_to_directions",
    "project_hec",
    "render_perspective",
    "sample_poses_by_distance",
]
