"""LiftBoxes on synthetic scenes with known answers."""
import numpy as np
import pytest

from pipeline import camera, lift


def _render_box_scene(width=160, height=120, box_lo=(-0.4, 2.6, -1.5), box_hi=(0.4, 3.4, -0.7), wall_y=5.0):
    """Ray-cast by hand: agent at the origin (camera 1.5 m above the floor), view 12
    (heading 0, elevation 0). An axis-aligned box in the agent frame, a wall behind it and the floor."""
    K = camera.intrinsics(width, height)
    rays_cam = camera.pixel_rays(width, height, K).reshape(-1, 3)
    R = camera.camera_rotation(0.0, 0.0)
    d = rays_cam @ R.T  # agent-frame directions with cam z = 1
    t = np.full(len(d), np.inf)
    lo, hi = np.array(box_lo), np.array(box_hi)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - 0) / d, (hi - 0) / d
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        hit_box = (tmax >= tmin) & (tmin > 0)
        t = np.where(hit_box, tmin, t)
        t_wall = np.where(d[:, 1] > 0, wall_y / d[:, 1], np.inf)
        t_floor = np.where(d[:, 2] < 0, -1.5 / d[:, 2], np.inf)
    t = np.minimum(t, np.minimum(t_wall, t_floor))
    depth = t.reshape(height, width).astype(np.float32)  # rays have cam-z 1: t is z-depth
    # the box's 2-D bounding box from projecting its corners
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    uv = camera.project(corners @ R, K)  # agent -> camera: R^T p
    box = [uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()]
    return depth, K, np.array([box])


@pytest.mark.parametrize("backend", ["open3d", "numpy"])
def test_box_at_known_distance_and_size(backend):
    depth, K, boxes = _render_box_scene()
    r = lift.lift_view(depth, boxes, K, heading=0.0, elevation=0.0, backend=backend).iloc[0]
    assert r.valid and r.reason == "ok"
    true_centre = np.array([0.0, 3.0, -1.1])
    # seen from above at 1.5 m: the top and front faces are visible
    assert r.distance == pytest.approx(np.linalg.norm(true_centre), rel=0.1)
    assert r["size"] == pytest.approx(0.8 * 0.8 * 0.8, rel=0.35)
    assert [r.pos_x, r.pos_y, r.pos_z] == pytest.approx(true_centre, abs=0.2)
    assert r.extent_x == pytest.approx(0.8, rel=0.1)


def test_backends_agree():
    depth, K, _ = _render_box_scene()
    a = lift.view_points(depth, K, "open3d")
    b = lift.view_points(depth, K, "numpy")
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_background_behind_thin_object_is_rejected():
    # a thin pole 0.1 m wide at 2 m with a wall at 2.6 m right behind; box padded around the pole
    depth, K, boxes = _render_box_scene(box_lo=(-0.05, 1.95, -1.5), box_hi=(0.05, 2.05, 0.5), wall_y=2.6)
    boxes = boxes + np.array([[-6, 0, 6, 0]])  # a loose detection box: mostly wall pixels
    r = lift.lift_view(depth, boxes, K, 0.0, 0.0, min_points=5).iloc[0]
    assert r.valid
    assert r.pos_y == pytest.approx(2.0, abs=0.15)


def test_invalid_cases_are_recorded_not_raised():
    depth, K, boxes = _render_box_scene()
    depth_nan = depth.copy()
    x1, y1, x2, y2 = boxes[0].astype(int)
    depth_nan[y1:y2 + 1, x1:x2 + 1] = np.nan
    tiny = np.array([[10, 10, 11, 11]])
    degenerate = np.array([[50, 50, 50, 60]])
    out = lift.lift_view(depth_nan, np.concatenate([boxes, tiny, degenerate]), K, 0.0, 0.0)
    assert out.reason.tolist() == ["no_depth", "too_few_points", "bad_box"]
    assert not out.valid.any()


def test_stacked_open3d_backprojection_matches_per_view_numpy():
    depth, K, boxes = _render_box_scene()
    stack = np.stack([depth, depth * 1.5, depth * 0.7])
    a = lift.view_points(stack, K, "open3d")
    b = np.stack([lift.view_points(d, K, "numpy") for d in stack])
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
    # a viewpoint's boxes in several views at once = each view on its own
    heads, elevs = [0.0, 0.5, 1.0], [0.0, -0.5, 0.5]
    vp = lift.lift_viewpoint(stack, np.repeat(boxes, 3, 0), np.arange(3), K, heads, elevs)
    for k in range(3):
        one = lift.lift_view(stack[k], boxes, K, heads[k], elevs[k]).iloc[0]
        np.testing.assert_allclose(vp.iloc[k][["pos_x", "pos_y", "pos_z", "distance"]].to_numpy(float),
                                   one[["pos_x", "pos_y", "pos_z", "distance"]].to_numpy(float), rtol=1e-4, atol=1e-4)
