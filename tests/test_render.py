"""Camera geometry and the embedded world's renderer, checked against hand-computed geometry."""
from __future__ import annotations

import math
import os

import h5py
import numpy as np
import pytest

from pipeline.perception import camera
from pipeline.errors import InputError
from pipeline.perception.open3d_loader import import_open3d
from pipeline.world.house import Box, House, Obj, Room, Viewpoint
from pipeline.world.render import (
    HouseRenderer, RenderError, gt_boxes_from_instance, gt_boxes_table, read_views, render_house,
)

W, H = 64, 48
F = (H / 2) / math.tan(math.radians(30))  # focal length for VFOV 60, written out independently of camera.py


def walls_around(x0, y0, x1, y1, t=0.1, h=2.6):
    """Four wall boxes whose inner faces are exactly at x0, x1, y0, y1."""
    cx, cy, ex, ey = (x0 + x1) / 2, (y0 + y1) / 2, x1 - x0 + 2 * t, y1 - y0 + 2 * t
    return [Box((cx, y0 - t / 2, h / 2), (ex, t, h)), Box((cx, y1 + t / 2, h / 2), (ex, t, h)),
            Box((x0 - t / 2, cy, h / 2), (t, ey, h)), Box((x1 + t / 2, cy, h / 2), (t, ey, h))]


def vp(i, x, y):
    return Viewpoint(f"{i:032x}", x, y, 1.5, 0)


@pytest.fixture(scope="module")
def room_house():
    """4 x 4 m room, camera at (2, 1), a cabinet straight ahead (front face y = 2.3, x 1.7..2.3,
    top z = 1.2), far wall at y = 4."""
    cab = Obj(7, "cabinet", 0, Box((2.0, 2.5, 0.6), (0.6, 0.4, 1.2)), (40, 90, 200))
    return House("roomhouse01", [Room(0, "bedroom", 0, 0, 4, 4)], [], walls_around(0, 0, 4, 4), [cab],
                 [vp(0, 2.0, 1.0), vp(1, 1.0, 3.2), vp(2, 3.1, 0.6)])


@pytest.fixture(scope="module")
def compass_house():
    """8 x 8 m room, camera at the centre (4, 4), an eye-level 0.3 m cube 1.5 m away in each
    of the four directions: id 1 at +y, 2 at +x, 3 at -y, 4 at -x."""
    s = (0.3, 0.3, 0.3)
    objs = [Obj(1, "ball", 0, Box((4.0, 5.5, 1.5), s), (200, 0, 0)),
            Obj(2, "lamp", 0, Box((5.5, 4.0, 1.5), s), (0, 200, 0)),
            Obj(3, "clock", 0, Box((4.0, 2.5, 1.5), s), (0, 0, 200)),
            Obj(4, "vase", 0, Box((2.5, 4.0, 1.5), s), (200, 200, 0))]
    return House("compass0001", [Room(0, "living room", 0, 0, 8, 8)], [], walls_around(0, 0, 8, 8), objs,
                 [vp(0, 4.0, 4.0)])


@pytest.fixture(scope="module")
def room_views(room_house):
    return HouseRenderer(room_house).render_viewpoint(0, W, H)


# -- camera -------------------------------------------------------------------------

def test_view_angles_index_convention():
    hd, el = camera.view_angles()
    assert hd.shape == el.shape == (36,)
    for k in range(12):
        for row, e in enumerate((-30, 0, 30)):
            i = 12 * row + k
            assert camera.view_index(k, row) == i
            assert math.isclose(hd[i], math.radians(30 * k), abs_tol=1e-12)
            assert math.isclose(el[i], math.radians(e), abs_tol=1e-12)


def test_intrinsics():
    K = camera.intrinsics(W, H)
    np.testing.assert_allclose(K, [[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]])
    with pytest.raises(ValueError):
        camera.intrinsics(0, 10)


def test_camera_rotation_axes():
    R = camera.view_rotations()
    np.testing.assert_allclose(np.einsum("vji,vjk->vik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0)
    # heading 0: forward +y, right +x, down -z; heading 90: forward +x, right -y
    np.testing.assert_allclose(camera.camera_rotation(0.0, 0.0), [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-12)
    np.testing.assert_allclose(camera.camera_rotation(np.pi / 2, 0.0)[:, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(camera.camera_rotation(np.pi / 2, 0.0)[:, 0], [0, -1, 0], atol=1e-12)
    # looking up 30 deg: forward has +z, image-down has a component along forward-horizontal
    Rup = camera.camera_rotation(0.0, np.pi / 6)
    np.testing.assert_allclose(Rup[:, 2], [0, math.cos(np.pi / 6), 0.5], atol=1e-12)
    assert Rup[2, 1] < 0 and Rup[1, 1] > 0


def test_relative_heading_elevation():
    h, e = camera.relative_heading_elevation([1, 0, 0, -1], [0, 1, -1, 0], [0, 1, 0, 0])
    np.testing.assert_allclose(h, [np.pi / 2, 0, np.pi, -np.pi / 2])
    np.testing.assert_allclose(e, [0, np.pi / 4, 0, 0])
    # consistent with camera_rotation: the forward axis of (h, e) points along (dx, dy, dz)
    d = np.array([0.3, -1.2, 0.4])
    hh, ee = camera.relative_heading_elevation(*d)
    np.testing.assert_allclose(camera.camera_rotation(hh, ee)[:, 2], d / np.linalg.norm(d), atol=1e-12)


def test_backproject_shape_and_values():
    K = camera.intrinsics(4, 3)
    depth = np.zeros((3, 4), np.float32)
    depth[1, 2] = 2.0
    pts = camera.backproject(depth, K)
    assert pts.shape == (12, 3)
    # pixel (u=2, v=1) centre (2.5, 1.5); principal point (2, 1.5)
    np.testing.assert_allclose(pts[1 * 4 + 2], [2.0 * 0.5 / K[0, 0], 0.0, 2.0], rtol=1e-6)
    assert not pts[depth.reshape(-1) == 0].any()
    np.testing.assert_allclose(camera.project(pts[[6]], K), [[2.5, 1.5]])


def test_import_open3d():
    o3d = import_open3d()
    assert hasattr(o3d.t.geometry, "RaycastingScene")


# -- renders vs geometry --------------------------------------------------------------

def test_output_shapes_and_dtypes(room_views):
    assert room_views["rgb"].shape == (36, H, W, 3) and room_views["rgb"].dtype == np.uint8
    assert room_views["depth"].shape == (36, H, W) and room_views["depth"].dtype == np.float32
    assert room_views["instance"].shape == (36, H, W) and room_views["instance"].dtype == np.int32
    assert (room_views["depth"] > 0).all()  # closed room: every ray hits something
    assert set(np.unique(room_views["instance"])) == {0, 7}


def test_wall_straight_ahead_depth_is_z_depth(room_views):
    d = room_views["depth"][12]  # heading 0, elevation 0: looking along +y from y = 1
    inst = room_views["instance"][12]
    assert math.isclose(d[H // 2, W // 2], 3.0, abs_tol=1e-4) and inst[H // 2, W // 2] == 0
    # z-depth, not ray length: the whole wall row at the horizon has the same depth
    row = d[H // 2 - 1, 16:48]
    np.testing.assert_allclose(row, 3.0, atol=1e-4)


def test_box_appears_where_intrinsics_predict(room_views):
    inst, d = room_views["instance"][12], room_views["depth"][12]
    # cabinet front face: y = 2.3 (1.3 m ahead), x 1.7..2.3, top edge z = 1.2 (0.3 m below the eye)
    u_lo, u_hi = W / 2 + F * (-0.3 / 1.3), W / 2 + F * (0.3 / 1.3)
    v_front = H / 2 + F * (0.3 / 1.3)
    v_top_back = H / 2 + F * (0.3 / 1.7)  # the top face is visible up to its back edge (y = 2.7)
    boxes = gt_boxes_from_instance(inst, min_pixels=1)
    assert len(boxes) == 1
    oid, x1, y1, x2, y2, n = boxes[0]
    assert oid == 7
    assert (x1, x2) == (math.ceil(u_lo - 0.5), math.floor(u_hi - 0.5) + 1)
    assert y1 == math.ceil(v_top_back - 0.5) and y2 == H
    assert n == int((inst == 7).sum())
    # below the front edge, the front face: z-depth exactly 1.3
    v = math.ceil(v_front) + 2
    assert inst[v, W // 2] == 7
    np.testing.assert_allclose(d[v, x1 + 1:x2 - 1], 1.3, atol=1e-4)
    # just outside the box's columns at that row: not the cabinet
    assert inst[v, x1 - 1] == 0 and inst[v, x2] == 0


def axis_depth(d):
    """Depth of a plane along the optical axis, from the 2x2 pixels around the image centre:
    1/depth is linear in the pixel offset on a plane, so their mean of 1/depth is exact."""
    return 1.0 / np.mean(1.0 / d[H // 2 - 1:H // 2 + 1, W // 2 - 1:W // 2 + 1])


def test_36_view_convention_sees_the_right_boxes(compass_house):
    out = HouseRenderer(compass_house).render_viewpoint(0, W, H)
    inst, d = out["instance"], out["depth"]
    c = (H // 2, W // 2)
    for k, oid in zip((0, 3, 6, 9), (1, 2, 3, 4)):
        assert inst[12 + k][c] == oid, f"view {12 + k} (heading {30 * k}) should see object {oid}"
        np.testing.assert_allclose(d[12 + k][c], 1.35, atol=1e-4)
    for k in (1, 2, 4, 5, 7, 8, 10, 11):
        assert inst[12 + k][c] == 0
        # the walls are 4 m away in each axis direction: an oblique wall at heading h is
        # 4 / max(|sin h|, |cos h|) along the optical axis
        h = math.radians(30 * k)
        np.testing.assert_allclose(axis_depth(d[12 + k]), 4.0 / max(abs(math.sin(h)), abs(math.cos(h))), rtol=1e-4)
    # row 0 looks down 30 deg: the optical axis meets the floor 1.5 / sin 30 = 3 m away;
    # row 2 looks up 30 deg: the ceiling (z = 2.6) 1.1 / sin 30 = 2.2 m away
    for k in range(12):
        np.testing.assert_allclose(axis_depth(d[k]), 3.0, rtol=1e-4)
        np.testing.assert_allclose(axis_depth(d[24 + k]), 2.2, rtol=1e-4)
    # heading turns clockwise (right = +x at heading 0): at heading 30 the +y ball is on the
    # left of the image, at heading 330 on the right
    _, cols13 = np.nonzero(inst[13] == 1)
    _, cols23 = np.nonzero(inst[23] == 1)
    assert cols13.size and cols23.size
    assert cols13.max() < W / 2 < cols23.min()
    # and the image's top is up: in view 12 the ball's rows straddle the horizon
    rows12, _ = np.nonzero(inst[12] == 1)
    assert rows12.min() < H / 2 < rows12.max()


def _on_surface(p, lo, hi, tol=2e-3):
    """Points that lie on the surface of the box [lo, hi]."""
    inside = ((p >= lo - tol) & (p <= hi + tol)).all(axis=1)
    on_face = (np.minimum(np.abs(p - lo), np.abs(p - hi)) < tol).any(axis=1)
    return inside & on_face


@pytest.mark.parametrize("vp_index", [0, 1, 2])
def test_backprojection_round_trip(room_house, vp_index):
    out = HouseRenderer(room_house).render_viewpoint(vp_index, W, H)
    v = room_house.viewpoints[vp_index]
    K = camera.intrinsics(W, H)
    R = camera.view_rotations()
    pts = camera.camera_to_world(camera.backproject(out["depth"], K), R, np.array([v.x, v.y, v.z]))  # (36, HW, 3)
    pts, inst = pts.reshape(-1, 3), out["instance"].reshape(-1)
    cab = room_house.objects[0].box
    on_cab = _on_surface(pts, np.array(cab.lo), np.array(cab.hi))
    assert (inst == 7).sum() > 0 and on_cab[inst == 7].all()
    # structure pixels lie on the room's boundary: floor, ceiling or an inner wall face
    s = pts[inst == 0]
    x, y, z = s.T
    tol = 2e-3
    on_room = ((np.abs(z) < tol) | (np.abs(z - 2.6) < tol) | (np.abs(x) < tol) | (np.abs(x - 4) < tol)
               | (np.abs(y) < tol) | (np.abs(y - 4) < tol))
    assert on_room.all()
    inside = (x > -tol) & (x < 4 + tol) & (y > -tol) & (y < 4 + tol) & (z > -tol) & (z < 2.6 + tol)
    assert inside.all()


def test_shading_has_texture_and_colour(room_views):
    rgb, inst = room_views["rgb"], room_views["instance"]
    cab = rgb[inst == 7].astype(int)
    assert (cab[:, 2] > cab[:, 0]).all()  # the blue cabinet stays blue under shading
    floor = rgb[0][inst[0] == 0]
    assert len(np.unique(floor.reshape(-1, 3), axis=0)) >= 2  # floor tiles: a pattern, not flat colour
    # different face orientations get different brightness (Lambert)
    walls = [rgb[12 + k, H // 2 - 1, W // 2].astype(int).sum() for k in (0, 3, 6, 9)]
    assert len(set(walls)) >= 3


def test_deterministic_renders(room_house):
    a = HouseRenderer(room_house).render_viewpoint(1, W, H)
    b = HouseRenderer(room_house).render_viewpoint(room_house.viewpoints[1], W, H)
    c = HouseRenderer(room_house).render_viewpoint(room_house.viewpoints[1].viewpoint, W, H)
    for k in a:
        assert np.array_equal(a[k], b[k]) and np.array_equal(a[k], c[k])


def test_bad_input_raises_named_errors(room_house):
    bad = House("badhouse001", room_house.rooms, [], room_house.walls,
                [Obj(3, "table", 0, Box((1, 1, 0.5), (0.5, 0.0, 1.0)), (1, 2, 3))], [])
    with pytest.raises(RenderError, match=r"badhouse001.*object_id=3.*extent") as e:
        HouseRenderer(bad)
    assert isinstance(e.value, InputError)
    with pytest.raises(RenderError, match="viewpoint"):
        HouseRenderer(room_house).render_viewpoint("nope", W, H)


# -- ground-truth boxes ------------------------------------------------------------

def test_gt_boxes_from_instance():
    a = np.zeros((6, 8), np.int32)
    a[1:3, 2:5] = 4  # 6 pixels, x 2..4, y 1..2
    a[5, 7] = 9  # 1 pixel
    a[0, 0] = -1  # miss: ignored
    assert gt_boxes_from_instance(a, 1) == [(4, 2, 1, 5, 3, 6), (9, 7, 5, 8, 6, 1)]
    assert gt_boxes_from_instance(a, 2) == [(4, 2, 1, 5, 3, 6)]
    assert gt_boxes_from_instance(np.zeros((3, 3), np.int32), 1) == []
    t = gt_boxes_table(np.stack([a, np.where(a == 4, 0, a)]), 1)
    assert t[["view", "object_id"]].values.tolist() == [[0, 4], [0, 9], [1, 9]]


# -- HDF5 --------------------------------------------------------------------------------

def test_hdf5_round_trip(room_house, tmp_path):
    path = tmp_path / "scan" / f"{room_house.scan}.h5"
    calls = []
    man = render_house(room_house, path, W, H, progress=lambda d, n: calls.append((d, n)))
    assert calls == [(1, 3), (2, 3), (3, 3)]
    assert list(man.columns) == ["scan", "viewpoint", "dataset", "key", "shape", "dtype"]
    assert len(man) == 9 and set(man["dataset"]) == {"rgb", "depth", "instance"}
    assert man.loc[man["dataset"] == "rgb", "shape"].iloc[0] == [36, H, W, 3]
    ref = HouseRenderer(room_house).render_viewpoint(2, W, H)
    got = read_views(path, room_house.viewpoints[2].viewpoint)
    for k in ("rgb", "depth", "instance"):
        assert got[k].dtype == ref[k].dtype and np.array_equal(got[k], ref[k])
    assert got["attrs"]["vfov_deg"] == 60.0 and got["attrs"]["width"] == W and got["attrs"]["height"] == H
    assert got["attrs"]["x"] == 3.1 and "view_index" in "".join(got["attrs"])
    np.testing.assert_allclose(got["attrs"]["K"], camera.intrinsics(W, H))
    with h5py.File(path) as f:
        assert f[man["key"].iloc[0]].chunks == (1, H, W, 3) and f[man["key"].iloc[0]].compression == "gzip"
    with pytest.raises(RenderError, match="not-a-viewpoint"):
        read_views(path, "not-a-viewpoint")


def test_hdf5_atomic_on_failure(room_house, tmp_path):
    path = tmp_path / "x.h5"

    def boom(done, total):
        if done == 2:
            raise RuntimeError("killed midway")

    with pytest.raises(RuntimeError, match="killed midway"):
        render_house(room_house, path, W, H, progress=boom)
    assert not path.exists() and os.listdir(tmp_path) == []
    # a previous complete file is left untouched by a failed rewrite
    render_house(room_house, path, W, H)
    before = path.read_bytes()
    with pytest.raises(RuntimeError):
        render_house(room_house, path, W, H, progress=boom)
    assert path.read_bytes() == before and os.listdir(tmp_path) == ["x.h5"]


def test_hdf5_deterministic_bytes(room_house, tmp_path):
    render_house(room_house, tmp_path / "a.h5", W, H)
    render_house(room_house, tmp_path / "b.h5", W, H)
    assert (tmp_path / "a.h5").read_bytes() == (tmp_path / "b.h5").read_bytes()
