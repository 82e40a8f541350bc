"""Camera geometry shared by the renderer and the point-cloud lifting stage.

Conventions (those of the Matterport3D simulator, so real and embedded data agree):

- World frame: metres, z up. Heading is measured clockwise (seen from above) from +y:
  heading 0 looks along +y, heading pi/2 along +x. Elevation is positive looking up.
  A direction with heading h and elevation e is (sin h cos e, cos h cos e, sin e).
- The 36 discretised views of a panorama: ``view = 12 * row + step`` with rows at elevation
  -30, 0, +30 degrees (row 0 looks down) and step i at heading i * 30 degrees, relative to
  the viewpoint's base heading 0. Vertical field of view 60 degrees.
- Camera frame: OpenCV, x right, y down, z forward (optical axis). ``camera_rotation``
  returns the world-from-camera rotation R: ``p_world = R @ p_cam + camera_position``.
- Pixels: pixel (u, v) (column u, row v) covers [u, u+1) x [v, v+1); its centre is at
  (u + 0.5, v + 0.5). Square pixels, principal point at the image centre (W/2, H/2).
- Depth: z-depth along the optical axis in metres (like Matterport3D's depth images, not
  the distance along the ray), 0 where nothing was hit.
"""
from __future__ import annotations

import numpy as np

N_VIEWS = 36
N_HEADINGS = 12
ELEVATIONS_DEG = (-30.0, 0.0, 30.0)
HEADING_STEP_DEG = 30.0
VFOV_DEG = 60.0

# Written into HDF5 attributes and manifests so a reader needs nothing but the file.
CONVENTIONS = {
    "view_index": "view = 12 * row + step; row 0/1/2 = elevation -30/0/+30 deg; step i = heading i*30 deg",
    "heading": "clockwise from +y (heading 0 looks along +y, pi/2 along +x), radians",
    "elevation": "positive looking up, radians",
    "camera_axes": "OpenCV: x right, y down, z forward; p_world = R @ p_cam + position",
    "depth": "z-depth along the optical axis in metres, 0 = no hit",
    "pixel_centre": "pixel (u, v) has its centre at (u + 0.5, v + 0.5); principal point (W/2, H/2)",
}


def view_angles() -> tuple[np.ndarray, np.ndarray]:
    """Headings and elevations (radians, float64, shape (36,)) of the 36 views."""
    idx = np.arange(N_VIEWS)
    headings = np.deg2rad((idx % N_HEADINGS) * HEADING_STEP_DEG)
    elevations = np.deg2rad(np.asarray(ELEVATIONS_DEG)[idx // N_HEADINGS])
    return headings, elevations


def view_index(heading_step: int, elevation_row: int) -> int:
    """Inverse of the index convention: step 0..11, row 0..2 (elevation -30, 0, +30)."""
    if not (0 <= heading_step < N_HEADINGS and 0 <= elevation_row < len(ELEVATIONS_DEG)):
        raise ValueError(f"heading_step must be 0..11 and elevation_row 0..2, got {heading_step}, {elevation_row}")
    return N_HEADINGS * elevation_row + heading_step


def intrinsics(width: int, height: int, vfov_deg: float = VFOV_DEG) -> np.ndarray:
    """3x3 pinhole K for a (height, width) image with the given vertical field of view."""
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got width={width}, height={height}")
    if not 0.0 < vfov_deg < 180.0:
        raise ValueError(f"vfov_deg must be in (0, 180), got {vfov_deg}")
    f = (height / 2.0) / np.tan(np.deg2rad(vfov_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def direction(heading, elevation) -> np.ndarray:
    """Unit world direction(s) for heading/elevation (broadcasting); shape (..., 3)."""
    h, e = np.asarray(heading, dtype=float), np.asarray(elevation, dtype=float)
    return np.stack(np.broadcast_arrays(np.sin(h) * np.cos(e), np.cos(h) * np.cos(e), np.sin(e)), axis=-1)


def camera_rotation(heading, elevation) -> np.ndarray:
    """World-from-camera rotation(s): columns are the camera's x (right), y (down) and
    z (forward) axes in world coordinates. Scalars give (3, 3); arrays give (..., 3, 3)."""
    h, e = np.broadcast_arrays(np.asarray(heading, dtype=float), np.asarray(elevation, dtype=float))
    sh, ch, se, ce = np.sin(h), np.cos(h), np.sin(e), np.cos(e)
    zero = np.zeros_like(h)
    forward = np.stack([sh * ce, ch * ce, se], axis=-1)
    right = np.stack([ch, -sh, zero], axis=-1)  # heading turns clockwise, so right is +x at heading 0
    down = np.stack([sh * se, ch * se, -ce], axis=-1)  # minus the camera up vector
    return np.stack([right, down, forward], axis=-1)


def view_rotations() -> np.ndarray:
    """(36, 3, 3) world-from-camera rotations of the 36 views."""
    return camera_rotation(*view_angles())


def wrap_angle(a):
    """Wrap radians to [-pi, pi)."""
    return (np.asarray(a, dtype=float) + np.pi) % (2 * np.pi) - np.pi


def relative_heading_elevation(dx, dy, dz) -> tuple[np.ndarray, np.ndarray]:
    """Heading and elevation (radians) of the displacement (dx, dy, dz), Matterport-style:
    heading = atan2(dx, dy) (clockwise from +y), elevation = atan2(dz, hypot(dx, dy))."""
    dx, dy, dz = (np.asarray(v, dtype=float) for v in (dx, dy, dz))
    return np.arctan2(dx, dy), np.arctan2(dz, np.hypot(dx, dy))


def pixel_rays(width: int, height: int, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) camera-frame ray directions through pixel centres, scaled so z = 1
    (so a ray parameter t along them *is* the z-depth)."""
    u = (np.arange(width) + 0.5 - K[0, 2]) / K[0, 0]
    v = (np.arange(height) + 0.5 - K[1, 2]) / K[1, 1]
    x, y = np.meshgrid(u, v)  # (H, W)
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points for a z-depth image: (..., H, W) -> (..., H*W, 3), row-major
    pixel order. Pixels with depth 0 (no hit) give the origin; mask them with
    ``depth.reshape(-1) > 0``."""
    depth = np.asarray(depth)
    if depth.ndim < 2:
        raise ValueError(f"depth must be (..., H, W), got shape {depth.shape}")
    h, w = depth.shape[-2:]
    rays = pixel_rays(w, h, K).astype(depth.dtype if depth.dtype.kind == "f" else np.float64)
    pts = depth[..., None] * rays
    return pts.reshape(*depth.shape[:-2], h * w, 3)


def camera_to_world(points_cam: np.ndarray, rotation: np.ndarray, position) -> np.ndarray:
    """p_world = R @ p_cam + position for (N, 3) points (or (..., N, 3) with (..., 3, 3) R)."""
    return np.einsum("...ij,...nj->...ni", rotation, points_cam) + np.asarray(position)[..., None, :]


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Continuous pixel coordinates (u, v) of camera-frame points (N, 3) with z > 0."""
    p = np.asarray(points_cam, dtype=float)
    return np.stack([K[0, 0] * p[..., 0] / p[..., 2] + K[0, 2], K[1, 1] * p[..., 1] / p[..., 2] + K[1, 2]], axis=-1)
