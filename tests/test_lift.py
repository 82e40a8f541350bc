"""LiftBoxes on synthetic scenes with known answers."""
import numpy as np
import pandas as pd
import pytest

from pipeline.perception import camera, lift, lift_fusion, lift_quality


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


# ----------------------------------------------------------------------------- multi-box scenes

def _raycast(objects, heading=0.0, elevation=0.0, wall_y=5.0, width=160, height=120):
    """Depth and instance ids (1..len(objects), 0 = wall/floor) of one view from the origin (camera
    1.5 m above the floor) of axis-aligned boxes ``objects`` [(lo, hi), ...] in the agent frame, a
    wall at y = wall_y and the floor; plus the instance-buffer boxes (xyxy, x2/y2 exclusive) of the
    objects that are visible, like the groundtruth detection backend makes them."""
    K = camera.intrinsics(width, height)
    d = camera.pixel_rays(width, height, K).reshape(-1, 3) @ camera.camera_rotation(heading, elevation).T
    t = np.full(len(d), np.inf)
    inst = np.zeros(len(d), np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k, (lo, hi) in enumerate(objects, start=1):
            t1, t2 = np.asarray(lo) / d, np.asarray(hi) / d
            tmin, tmax = np.nanmax(np.minimum(t1, t2), axis=1), np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (tmax >= tmin) & (tmin > 0) & (tmin < t)
            t, inst = np.where(hit, tmin, t), np.where(hit, k, inst)
        for tt in (np.where(d[:, 1] > 0, wall_y / d[:, 1], np.inf), np.where(d[:, 2] < 0, -1.5 / d[:, 2], np.inf)):
            inst = np.where(tt < t, 0, inst)
            t = np.minimum(t, tt)
    inst = inst.reshape(height, width)
    boxes = {}
    for k in range(1, len(objects) + 1):
        ys, xs = np.nonzero(inst == k)
        if len(ys):
            boxes[k] = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], float)
    return t.reshape(height, width).astype(np.float32), inst, boxes, K


def _measured_pixels_precision(depth, inst, box, k, K, heading=0.0, elevation=0.0):
    _, pix = lift.lift_viewpoint(depth[None], box[None], [0], K, [heading], [elevation], backend="numpy",
                                 return_pixels=True)
    return float((inst[pix.y, pix.x] == k).mean()), len(pix)


def test_object_against_a_wall_keeps_only_its_own_pixels():
    # a cabinet touching the wall behind it: the wall beside and above it is continuous with its top
    # face in depth, only the concave crease separates them
    lo, hi = (-0.45, 3.0, -1.5), (0.45, 3.6, -0.6)
    depth, inst, boxes, K = _raycast([(lo, hi)], wall_y=3.6)
    r = lift.lift_view(depth, boxes[1][None], K, 0.0, 0.0).iloc[0]
    precision, n = _measured_pixels_precision(depth, inst, boxes[1], 1, K)
    assert precision == 1.0 and n > 100
    assert r.valid and not r.truncated
    assert [r.extent_x, r.extent_y, r.extent_z] == pytest.approx([0.9, 0.6, 0.9], rel=0.1)
    assert r["size"] == pytest.approx(0.9 * 0.6 * 0.9, rel=0.25)


def test_neighbour_on_the_same_support_is_excluded():
    # a kettle standing on a counter, a second object right behind it: the kettle's box holds counter
    # top and the neighbour's pixels; neither may enter its extent
    counter = ((-1.0, 2.8, -1.5), (1.0, 3.4, -0.6))
    kettle = ((-0.1, 3.0, -0.6), (0.1, 3.2, -0.35))
    behind = ((-0.3, 3.25, -0.6), (0.3, 3.4, -0.1))
    depth, inst, boxes, K = _raycast([counter, kettle, behind], wall_y=3.4)
    precision, _ = _measured_pixels_precision(depth, inst, boxes[2], 2, K)
    assert precision > 0.95
    r = lift.lift_view(depth, boxes[2][None], K, 0.0, 0.0, min_points=5).iloc[0]
    assert r.valid
    assert r.extent_z == pytest.approx(0.25, abs=0.05)
    assert r.pos_z == pytest.approx(-0.475, abs=0.05)


def test_truncated_box_is_flagged_and_fused_with_the_neighbouring_view():
    # a table cut by the right border of view 0 (heading 0) is whole in the next view (heading 30 deg)
    table = ((1.8, 3.0, -1.5), (3.0, 3.4, -0.75))
    h0, h1 = 0.0, np.deg2rad(30.0)
    d0, _, b0, K = _raycast([table], heading=h0, wall_y=6.0)
    d1, _, b1, _ = _raycast([table], heading=h1, wall_y=6.0)
    res = lift.lift_viewpoint(np.stack([d0, d1]), np.stack([b0[1], b1[1]]), [0, 1], K, [h0, h1], [0.0, 0.0])
    assert res.truncated.tolist() == [True, False]
    assert res.extent_x[0] < 0.9 * 1.2  # a lower bound from the cut view
    fused = lift_fusion.fuse_viewpoint(res.assign(view=[0, 1], class_id=7))
    assert fused.object_group.tolist() == [0, 0]
    true_size = 1.2 * 0.4 * 0.75
    assert fused["size"].tolist() == pytest.approx([true_size] * 2, rel=0.3)
    assert fused.size_view[0] < fused["size"][0]


def test_same_class_objects_seen_in_one_view_are_not_fused():
    # two chairs touching side by side, fronts flush: one view's detections are two objects, whatever
    # their 3-D overlap; their shared front plane runs into each other's ring, so both boxes fall back
    # to all their pixels
    a, b = ((-0.5, 3.0, -1.5), (0.0, 3.5, -0.6)), ((0.0, 3.0, -1.5), (0.5, 3.5, -0.6))
    depth, _, boxes, K = _raycast([a, b])
    res = lift.lift_viewpoint(depth[None], np.stack([boxes[1], boxes[2]]), [0, 0], K, [0.0], [0.0])
    fused = lift_fusion.fuse_viewpoint(res.assign(view=0, class_id=3))
    assert res.valid.all()
    assert fused.object_group.nunique() == 2
    assert fused["size"].tolist() == pytest.approx(res["size"].tolist())
    assert res.extent_x.tolist() == pytest.approx([0.5, 0.5], rel=0.15)


def test_floor_completion_restores_a_hidden_lower_part():
    # a step behind a lower step: only its top part is visible above the front step
    front, back = ((-0.5, 3.0, -1.5), (0.5, 3.3, -1.25)), ((-0.5, 3.3, -1.5), (0.5, 3.6, -1.0))
    depth, _, boxes, K = _raycast([front, back])
    res = lift.lift_viewpoint(depth[None], boxes[2][None], [0], K, [0.0], [0.0], camera_height=1.5, min_points=5)
    obj = res.assign(view=0, class_id=5, class_name="stairs")
    assert obj.extent_z[0] < 0.35  # measured: only the visible part above the front step
    plain = lift_fusion.fuse_viewpoint(obj, camera_height=1.5)
    done = lift_fusion.fuse_viewpoint(obj, camera_height=1.5, floor_classes=["stairs"])
    assert not plain.amodal_floor[0] and done.amodal_floor[0]
    assert done.extent_z[0] == pytest.approx(0.5, abs=0.03)
    assert done.pos_z[0] == pytest.approx(-1.25, abs=0.03)
    assert done.size_measured[0] == pytest.approx(plain["size"][0])
    other = lift_fusion.fuse_viewpoint(obj, camera_height=1.5, floor_classes=["chair"])
    assert other.extent_z[0] == pytest.approx(obj.extent_z[0])


def test_backends_agree_on_a_viewpoint():
    table = ((1.2, 3.0, -1.5), (2.4, 3.8, -0.75))
    views = [_raycast([table], heading=h) for h in (0.0, np.deg2rad(30.0))]
    depth = np.stack([v[0] for v in views])
    boxes = np.stack([v[2][1] for v in views])
    K = views[0][3]
    args = (depth, boxes, [0, 1], K, [0.0, np.deg2rad(30.0)], [0.0, 0.0])
    a, b = lift.lift_viewpoint(*args, backend="open3d"), lift.lift_viewpoint(*args, backend="numpy")
    cols = ["pos_x", "pos_y", "pos_z", "distance", "size", "extent_x", "extent_y", "extent_z"]
    np.testing.assert_allclose(a[cols].to_numpy(float), b[cols].to_numpy(float), rtol=1e-4, atol=1e-4)
    assert a.n_points.tolist() == b.n_points.tolist()


def test_floor_standing_classes_come_from_the_given_scans():
    gt = __import__("pandas").DataFrame({
        "scan": ["a"] * 4 + ["b"] * 2, "class_name": ["chair", "chair", "picture", "lamp", "lamp", "lamp"],
        "cz": [0.45, 0.46, 1.5, 0.9, 0.25, 0.25], "ez": [0.9, 0.92, 0.6, 0.5, 0.5, 0.5]})
    vps = __import__("pandas").DataFrame({"scan": ["a", "b"], "z": [1.5, 1.5], "height": [1.5, 1.5]})
    assert lift_fusion.floor_standing_classes(gt, vps, ["a"]) == ["chair"]  # the lamp of scan a is on a table
    assert lift_fusion.floor_standing_classes(gt, vps, ["b"]) == ["lamp"]


def test_lifting_errors_reports_all_and_untruncated_boxes():
    pd = __import__("pandas")
    gt = pd.DataFrame({"scan": "s", "object_id": [1, 2], "cx": [0.0, 0.0], "cy": [2.0, 4.0], "cz": [1.5, 1.5],
                       "ex": 1.0, "ey": 1.0, "ez": 1.0})
    vps = pd.DataFrame({"scan": ["s"], "viewpoint": ["v"], "x": [0.0], "y": [0.0], "z": [1.5]})
    obj = pd.DataFrame({"scan": "s", "viewpoint": "v", "gt_object_id": [1, 2, -1, 2], "valid": [True, True, True, False],
                        "distance": [2.2, 4.0, 1.0, 9.0], "size": [1.0, 0.5, 3.0, 9.0], "truncated": [False, True, False, False],
                        "size_measured": [0.5, 0.5, 3.0, 9.0], "distance_measured": [2.2, 4.0, 1.0, 9.0]})
    q = lift_quality.lifting_errors(obj, gt, vps)
    assert q["n"] == 2 and q["matched"] == 3 and q["matched_invalid"] == 1
    assert q["median_rel_size_error"] == pytest.approx(0.25)   # errors 0 and 0.5
    assert q["median_rel_distance_error"] == pytest.approx(0.05)
    assert q["untruncated"]["n"] == 1 and q["untruncated"]["median_rel_size_error"] == pytest.approx(0.0)
    assert q["measured_only"]["median_rel_size_error"] == pytest.approx(0.5)
    assert "definition" in q


# ----------------------------------------------------------------------------- same results as the numpy version

FLOAT_TOL = dict(rtol=1e-5, atol=1e-6)  # open3d: coordinates within float32 rounding (1e-6 m at a few metres)


def _assert_same(new: "pd.DataFrame", old: "pd.DataFrame", exact: bool):
    if "amodal_depth" in new and "amodal_depth" not in old:  # added after the oracle was frozen
        assert not new["amodal_depth"].any()  # and off unless a depth_prior is given
        new = new.drop(columns="amodal_depth")
    assert list(new.columns) == list(old.columns)
    assert new.dtypes.tolist() == old.dtypes.tolist()
    for c in old.columns:
        a, b = new[c].to_numpy(), old[c].to_numpy()
        if a.dtype.kind == "f" and not exact:
            np.testing.assert_allclose(a, b, err_msg=c, **FLOAT_TOL)
        else:
            np.testing.assert_array_equal(a, b, err_msg=c)


def _compare_viewpoint(depth, boxes, views, K, heads, elevs, classes, floor=(), min_points=20):
    """lift_viewpoint (+ return_pixels) and fuse_viewpoint against the frozen numpy implementation,
    both backends; returns the number of valid boxes."""
    import pandas as pd
    import lift_reference

    for backend in ("numpy", "open3d"):
        args = (depth, boxes, views, K, heads, elevs)
        new, new_pix = lift.lift_viewpoint(*args, min_points=min_points, backend=backend, return_pixels=True)
        old, old_pix = lift_reference.lift_viewpoint(*args, min_points=min_points, backend=backend, return_pixels=True)
        _assert_same(new, old, exact=backend == "numpy")
        pd.testing.assert_frame_equal(new_pix, old_pix)
        meta = pd.DataFrame({"view": views, "class_id": classes, "class_name": [f"c{c}" for c in classes]})
        _assert_same(lift_fusion.fuse_viewpoint(pd.concat([meta, new], axis=1), 1.5, floor),
                     lift_reference.fuse_viewpoint(pd.concat([meta, old], axis=1), 1.5, floor),
                     exact=backend == "numpy")
    return int(new.valid.sum())


def _synthetic_viewpoint():
    """The scenes above as the views of one viewpoint, with their instance boxes, loose and shifted
    copies of them, boxes cut by the border, degenerate ones and a patch of missing depth."""
    scenes = [
        _raycast([((-0.45, 3.0, -1.5), (0.45, 3.6, -0.6))], wall_y=3.6),
        _raycast([((-1.0, 2.8, -1.5), (1.0, 3.4, -0.6)), ((-0.1, 3.0, -0.6), (0.1, 3.2, -0.35)),
                  ((-0.3, 3.25, -0.6), (0.3, 3.4, -0.1))], wall_y=3.4),
        _raycast([((1.8, 3.0, -1.5), (3.0, 3.4, -0.75))], heading=0.0, wall_y=6.0),
        _raycast([((1.8, 3.0, -1.5), (3.0, 3.4, -0.75))], heading=np.deg2rad(30.0), wall_y=6.0),
        _raycast([((-0.5, 3.0, -1.5), (0.0, 3.5, -0.6)), ((0.0, 3.0, -1.5), (0.5, 3.5, -0.6))]),
        _raycast([((-0.5, 3.0, -1.5), (0.5, 3.3, -1.25)), ((-0.5, 3.3, -1.5), (0.5, 3.6, -1.0))]),
        _raycast([((-0.05, 1.95, -1.5), (0.05, 2.05, 0.5))], wall_y=2.6),
    ]
    depth = np.stack([s[0] for s in scenes])
    depth[0, 10:30, 20:60] = np.nan  # missing depth: a hole, and a box lying in it
    depth[1, 0:8, :] = 0.0
    K = scenes[0][3]
    rng = np.random.default_rng(3)
    boxes, views = [], []
    for v, (_, _, b, _) in enumerate(scenes):
        for box in b.values():
            for pad in ([0, 0, 0, 0], [-6, -3, 6, 3], [-2, 0, 2, 0]):
                boxes.append(box + pad)
                views.append(v)
        for _ in range(6):  # anywhere, also over the border
            x, y = rng.uniform(-20, 170), rng.uniform(-20, 130)
            boxes.append([x, y, x + rng.uniform(1, 60), y + rng.uniform(1, 50)])
            views.append(v)
    boxes += [[22, 12, 50, 28], [40, 40, 40, 60], [10, 10, 11, 11], [155, 100, 175, 140]]
    views += [0, 2, 3, 4]
    heads = np.deg2rad([0.0, 0.0, 0.0, 30.0, 0.0, 0.0, 0.0])
    return depth, np.array(boxes, float), np.array(views), K, heads, np.zeros(len(scenes))


def test_kernels_match_the_numpy_version_on_synthetic_scenes():
    depth, boxes, views, K, heads, elevs = _synthetic_viewpoint()
    classes = np.arange(len(boxes)) % 3
    n_valid = _compare_viewpoint(depth, boxes, views, K, heads, elevs, classes, floor=["c1"])
    assert n_valid > len(boxes) // 2
    _compare_viewpoint(depth, boxes, views, K, heads, elevs, classes, min_points=1)


def test_blocking_pixels_match_the_numpy_version():
    import lift_reference

    depth = _synthetic_viewpoint()[0]
    np.testing.assert_array_equal(lift.blocking_pixels(depth), lift_reference.blocking_pixels(depth))
    np.testing.assert_array_equal(lift.blocking_pixels(depth[2]), lift_reference.blocking_pixels(depth[2]))


def test_kernels_match_the_numpy_version_on_rendered_viewpoints():
    # a generated house, every viewpoint's 36 views at 160x120: instance boxes and jittered copies
    from pipeline.world import generate
    from pipeline.world.render import HouseRenderer, gt_boxes_table

    cfg = generate.WorldConfig()
    house = generate.generate_house(generate.house_rng(cfg, "seen", 0, 1), "liftEquivalence", cfg)
    renderer = HouseRenderer(house)
    K = camera.intrinsics(160, 120)
    heads, elevs = camera.view_angles()
    rng = np.random.default_rng(0)
    n_boxes = 0
    for vp in house.viewpoints[:6]:
        v = renderer.render_viewpoint(vp)
        gt = gt_boxes_table(v["instance"], min_pixels=5)
        boxes = gt[["x1", "y1", "x2", "y2"]].to_numpy(float)
        boxes = np.concatenate([boxes, boxes + rng.normal(0, 2.0, boxes.shape)])
        views = np.concatenate([gt.view.to_numpy()] * 2)
        classes = np.concatenate([gt.object_id.to_numpy() % 7] * 2)
        _compare_viewpoint(v["depth"], boxes, views, K, heads, elevs, classes, floor=["c1", "c2"])
        n_boxes += len(boxes)
    assert n_boxes > 500


@pytest.mark.slow
def test_kernels_work_where_no_cache_can_be_written():
    # a read-only install with no writable cache dir: numba finds no cache locator, the kernels are
    # compiled in memory (simulated by allowing only a locator that never applies)
    import os
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    code = ("import numpy as np, test_lift\nfrom pipeline.perception import lift\n"
            "assert type(lift._measure._cache).__name__ == 'NullCache', lift._measure._cache\n"
            "d, K, b = test_lift._render_box_scene()\n"
            "r = lift.lift_view(d, b, K, 0.0, 0.0, backend='numpy').iloc[0]\n"
            "print(repr(float(r['size'])), int(r.n_points))\n")
    env = {**os.environ, "NUMBA_CACHE_LOCATOR_CLASSES": "ZipCacheLocator",
           "PYTHONPATH": os.pathsep.join([str(repo), str(repo / "tests")])}
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    depth, K, boxes = _render_box_scene()
    r = lift.lift_view(depth, boxes, K, 0.0, 0.0, backend="numpy").iloc[0]
    assert p.stdout.split() == [repr(float(r["size"])), str(int(r.n_points))]


def test_depth_completion_adds_the_hidden_back_of_a_face_on_object():
    # a wardrobe 2 m ahead (+y) seen face-on: only its front face has points, 1 cm "deep"
    obj = pd.DataFrame({"view": [0, 1], "class_id": [4, 9], "class_name": ["closet", "lamp"], "valid": True,
                        "pos_x": [0.0, -1.0], "pos_y": [2.005, -1.5], "pos_z": [-0.5, 0.0],
                        "extent_x": [1.2, 0.4], "extent_y": [0.01, 0.4], "extent_z": [2.0, 0.5]})
    obj = obj.assign(distance=np.linalg.norm(obj[["pos_x", "pos_y", "pos_z"]].to_numpy(), axis=1),
                     size=obj.extent_x * obj.extent_y * obj.extent_z)
    gt = pd.DataFrame({"scan": "a", "class_name": ["closet", "closet", "closet", "lamp"],
                       "ex": [1.0, 0.6, 1.4, 0.3], "ey": [0.5, 1.2, 0.6, 0.3]})
    prior = lift_fusion.class_depth_prior(gt, ["a"])
    assert prior == {"closet": pytest.approx(0.6), "lamp": pytest.approx(0.3)}
    assert lift_fusion.class_depth_prior(gt, ["b"]) == {}
    done = lift_fusion.fuse_viewpoint(obj, depth_prior=prior)
    assert done.amodal_depth.tolist() == [True, False]  # the lamp is thicker than its prior
    assert done.extent_y[0] == pytest.approx(0.6) and done.extent_x[0] == pytest.approx(1.2)
    assert done.pos_y[0] - done.extent_y[0] / 2 == pytest.approx(2.0)  # front face stays, back goes away
    assert done.size_measured[0] == pytest.approx(obj["size"][0])
    assert done["size"][0] == pytest.approx(1.2 * 0.6 * 2.0)
    behind = lift_fusion.fuse_viewpoint(obj.assign(pos_y=[-2.005, -1.5]), depth_prior=prior)
    assert behind.pos_y[0] + behind.extent_y[0] / 2 == pytest.approx(-2.0)  # camera on the other side
    with pytest.raises(ValueError, match="class_name"):
        lift_fusion.fuse_viewpoint(obj.drop(columns="class_name"), depth_prior=prior)
