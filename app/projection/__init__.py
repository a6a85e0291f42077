"""Map projection: HEC panoramas of the map along its trajectory, and perspective renders for any camera.

- :mod:`app.projection.hec`: HEC / cube face geometry (forward, inverse, pixels <-> directions).
- :mod:`app.projection.intensity`: whole-map rank equalization, CLAHE.
- :mod:`app.projection.sampling`: projection poses every ``interval_m`` along a trajectory.
- :mod:`app.projection.render`: the splat z-buffer (soft z-buffer, hole filling) and perspective renders.
- :mod:`app.projection.panorama`: :class:`MapProjector` (one prepared map), :class:`Panorama` and
  :func:`render_perspective`.
"""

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
