"""Matterport3D skyboxes -> the 36 R2R views (pipeline/perception/skybox.py), checked against the
embedded world's direct ray-cast renders, the documented face table and heading convention,
and bad input."""
from __future__ import annotations

import dataclasses
import io
import json
import math
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from PIL import Image

from pipeline.errors import InputError
from pipeline.perception import camera
from pipeline.perception import skybox as sb
from pipeline.world import write
from pipeline.world.generate import WorldConfig, generate_house, house_rng, random_scan_id
from pipeline.world.house import Box, House, Obj, Room, Viewpoint
from pipeline.world.render import HouseRenderer, read_views

REPO = Path(__file__).resolve().parents[1]
W, H = 160, 120  # the embedded world's default view size
FACE = 256  # WriteSkyboxes' default face size


def _house() -> House:
    cfg = WorldConfig(seed=1, n_train_houses=1, n_unseen_houses=0, n_test_houses=0, rooms_per_house=(3, 3),
                      viewpoints_per_house=(5, 6))
    rng = house_rng(cfg, "seen", 0, 0)
    h = generate_house(rng, random_scan_id(rng), cfg)
    # three viewpoints (in different rooms where the house allows) keep the test fast
    picked, seen = [], set()
    for v in h.viewpoints:
        if v.room_id not in seen or len(h.rooms) < 3:
            picked.append(v)
            seen.add(v.room_id)
    return dataclasses.replace(h, viewpoints=picked[:3], edges=[])


def _write_connectivity(h: House, root, seed=0) -> tuple[dict, object]:
    recs = write.connectivity_records(h, np.random.default_rng(seed))
    f = root / "connectivity" / f"{h.scan}_connectivity.json"
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text(json.dumps(recs))
    return sb.load_poses(f), f


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A generated 3-room house, its connectivity file (tilted poses) and skyboxes written in
    Matterport's layout (faces + MatterSim's small strip + depth strip)."""
    root = tmp_path_factory.mktemp("sky")
    h = _house()
    poses, conn = _write_connectivity(h, root)
    write.write_skyboxes(h, poses, root / "scans", face_size=FACE, depth_size=FACE, small=True)
    return {"house": h, "poses": poses, "conn": conn, "skybox_dir": root / "scans", "root": root}


@pytest.fixture(scope="module")
def direct(world):
    hr = HouseRenderer(world["house"])
    return {v.viewpoint: hr.render_viewpoint(v, W, H) for v in world["house"].viewpoints}


def _copy_scan(world, tmp_path):
    dst = tmp_path / "scans"
    shutil.copytree(world["skybox_dir"], dst)
    return dst


# -- geometry ------------------------------------------------------------------------

def test_face_table_is_the_documented_one():
    u, v = 0.3, -0.6
    documented = [(-u, -1, -v), (-u, v, -1), (-1, v, u), (u, v, 1), (1, v, -u), (-u, 1, v)]
    for k, ray in enumerate(documented):
        np.testing.assert_allclose(sb.FACE_AXES[k] @ [u, v, 1], ray)
        assert math.isclose(np.linalg.det(sb.FACE_AXES[k]), 1.0)
    rays = sb.face_rays(8)
    face, fu, fv = sb.lookup(rays)
    t = (np.arange(8) + 0.5) / 4 - 1
    assert (face == np.arange(6)[:, None, None]).all()
    np.testing.assert_allclose(fu, np.broadcast_to(t[None, None, :], fu.shape))
    np.testing.assert_allclose(fv, np.broadcast_to(t[None, :, None], fv.shape))


def _smooth_skybox(n, radius=2.0):
    """Faces coloured by a smooth function of the pose-frame direction; depth = a sphere."""
    def colour(d):
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        return np.clip(128 + 100 * d, 0, 255)

    faces = np.rint(colour(sb.face_rays(n))).astype(np.uint8)
    depth = np.full((n, 6 * n), round(radius * sb.DEPTH_UNITS_PER_M), np.uint16)
    return sb.Skybox(np.concatenate(list(faces), axis=1), depth), colour


def _rotation(seed):
    q = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))[0]
    return q * np.sign(np.linalg.det(q))


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_renderer_samples_the_pose_frame_direction(backend):
    """Under an arbitrary rotation, each view pixel gets the colour of its world ray taken to
    the pose frame (R.T d), and the constant 2 m range becomes z-depth 2 cos(angle)."""
    sky, colour = _smooth_skybox(128)
    R = _rotation(3)
    out = sb.SkyboxRenderer(64, 48, backend=backend).render(sky, R)
    K = camera.intrinsics(64, 48)
    rays = camera.pixel_rays(64, 48, K)
    d_world = np.einsum("vij,hwj->vhwi", camera.view_rotations(), rays)
    want = colour(np.einsum("ji,vhwj->vhwi", R, d_world))
    assert out["rgb"].shape == (36, 48, 64, 3) and out["rgb"].dtype == np.uint8
    assert np.abs(out["rgb"] - want).max() <= 1.5  # bilinear on a smooth field, 8-bit faces
    # (depth is interpolated in inverse face z-depth, exact on planes: a sphere is off by < 1e-4)
    np.testing.assert_allclose(out["depth"], np.broadcast_to(2.0 / np.linalg.norm(rays, axis=-1), (36, 48, 64)),
                               rtol=1e-4)


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_depth_of_a_plane_is_exact_so_lifting_sees_no_creases(backend):
    """A floor 1.5 m below the camera: the rendered z-depth is the ray's own intersection (not the
    nearest texel's, a staircase whose second differences LiftBoxes would read as creases)."""
    from pipeline.perception import lift

    n = 96
    rays = sb.face_rays(n)  # pose frame, y down
    t = np.where(rays[..., 1] > 0, 1.5 / np.maximum(rays[..., 1], 1e-9), 0.0)
    rng = np.where(t * np.linalg.norm(rays, axis=-1) < 12.0, t * np.linalg.norm(rays, axis=-1), 0.0)
    depth = np.concatenate(list(np.round(rng * sb.DEPTH_UNITS_PER_M).astype(np.uint16)), axis=1)
    sky = sb.Skybox(np.zeros((n, 6 * n, 3), np.uint8), depth)
    R = _rotation(3)
    out = sb.SkyboxRenderer(64, 48, backend=backend).render(sky, R)
    K = camera.intrinsics(64, 48)
    q = np.einsum("ji,vjk,hwk->vhwi", R, camera.view_rotations(), camera.pixel_rays(64, 48, K))
    want = np.where(q[..., 1] > 0, 1.5 / np.maximum(q[..., 1], 1e-9), 0.0)
    near = (want > 0) & (want < 2.5)  # from ~2.8 m on, 96 px texels spread > DEPTH_BLEND_REL: nearest
    np.testing.assert_allclose(out["depth"][near], want[near], rtol=2e-4)
    inner = near.copy()
    inner[:, [0, -1], :] = inner[:, :, [0, -1]] = False
    assert lift.blocking_pixels(out["depth"])[inner].mean() < 0.01


def test_backends_agree():
    sky, _ = _smooth_skybox(96)
    sky.rgb[::7] = 255 - sky.rgb[::7]  # sharp rows, so the texel choice matters
    sky.depth[:, ::5] = 9000
    R = _rotation(5)
    a = sb.SkyboxRenderer(80, 60, backend="numba").render(sky, R)
    b = sb.SkyboxRenderer(80, 60, backend="torch").render(sky, R)
    assert np.abs(a["rgb"].astype(int) - b["rgb"]).max() <= 1
    # texel-boundary ties only (the interpolated depth agrees to float32 rounding)
    assert np.mean(~np.isclose(a["depth"], b["depth"], rtol=1e-5, atol=0)) < 1e-3


# -- the embedded world's skyboxes --------------------------------------------------------------

def test_world_writes_matterport_files_and_tilted_poses(world):
    h, d = world["house"], sb.scan_skybox_dir(world["skybox_dir"], world["house"].scan)
    pano = h.viewpoints[0].viewpoint
    for k in range(6):
        with Image.open(d / f"{pano}_skybox{k}_sami.jpg") as im:
            assert im.format == "JPEG" and im.mode == "RGB" and im.size == (FACE, FACE)
    with Image.open(d / f"{pano}_skybox_small.jpg") as im:
        assert im.size == (6 * FACE, FACE)
    with Image.open(d / f"{pano}_skybox_depth_small.png") as im:
        assert im.format == "PNG" and im.mode == "I;16" and im.size == (6 * FACE, FACE)
    tilts = []
    for m in world["poses"].values():
        R = m[:3, :3]
        assert np.abs(R @ R.T - np.eye(3)).max() < 1e-5 and np.linalg.det(R) > 0
        assert np.abs(R - np.eye(3)).max() > 0.5  # not the identity
        assert R[2, 1] < -0.99  # the skybox frame's y points down, as in every real pose
        tilts.append(math.degrees(math.asin(math.hypot(R[0, 1], R[1, 1]))))
    assert max(tilts) <= 2.0 + 1e-3 and np.mean(tilts) > 0.3  # leaned by up to 2 degrees


def test_skybox_views_match_direct_renders(world, direct, tmp_path):
    """Skybox -> 36 views against the direct ray cast at the same resolution: PSNR >= 30 dB,
    median relative depth error < 1 % away from depth edges, through render_scan and the HDF5
    every downstream stage reads."""
    h5 = tmp_path / "views.h5"
    manifest, stats = sb.render_scan(world["skybox_dir"], world["house"].scan, world["poses"], h5, W, H)
    assert stats["rendered"] == len(world["poses"]) and stats["skipped"] == []
    assert set(manifest["dataset"]) == {"rgb", "depth", "instance"}
    for pano, ref in direct.items():
        got = read_views(h5, pano)
        assert got["rgb"].shape == ref["rgb"].shape and got["depth"].dtype == np.float32
        q = sb.compare_views(got, ref)
        assert q["psnr"] >= 30.0, (pano, q)
        assert q["depth_rel_median"] < 0.01, (pano, q)
        assert q["depth_pixels"] > 0.7
        assert (got["instance"] == -1).all()  # no ground truth given
        assert got["attrs"]["source"] == "skybox"


def test_small_strip_and_faces_give_the_same_views(world):
    h = world["house"]
    pano = h.viewpoints[1].viewpoint
    R = world["poses"][pano][:3, :3]
    faces = sb.read_skybox(world["skybox_dir"], h.scan, pano, rgb="faces")
    small = sb.read_skybox(world["skybox_dir"], h.scan, pano, rgb="small")
    assert faces.rgb.shape == small.rgb.shape == (FACE, 6 * FACE, 3)
    r = sb.SkyboxRenderer(W, H)
    a, b = r.render(faces, R), r.render(small, R)
    assert sb.compare_views(a, b)["psnr"] > 38  # the strip is re-encoded once more
    np.testing.assert_array_equal(a["depth"], b["depth"])


def _compass_house():
    """8 x 8 m room, camera at the centre (4, 4), an eye-level 0.3 m cube 1.5 m away in each
    direction, each its own colour: red at +y, green at +x, blue at -y, yellow at -x."""
    s = (0.3, 0.3, 0.3)
    walls = [Box((4, -0.05, 1.3), (8.2, 0.1, 2.6)), Box((4, 8.05, 1.3), (8.2, 0.1, 2.6)),
             Box((-0.05, 4, 1.3), (0.1, 8.2, 2.6)), Box((8.05, 4, 1.3), (0.1, 8.2, 2.6))]
    objs = [Obj(1, "ball", 0, Box((4.0, 5.5, 1.5), s), (230, 0, 0)),
            Obj(2, "lamp", 0, Box((5.5, 4.0, 1.5), s), (0, 230, 0)),
            Obj(3, "clock", 0, Box((4.0, 2.5, 1.5), s), (0, 0, 230)),
            Obj(4, "vase", 0, Box((2.5, 4.0, 1.5), s), (230, 230, 0))]
    return House("compass0001", [Room(0, "living room", 0, 0, 8, 8)], [], walls, objs,
                 [Viewpoint("c" * 32, 4.0, 4.0, 1.5, 0)])


def test_heading_convention_puts_a_known_object_where_it_belongs(tmp_path):
    """Heading 90 deg (clockwise from +y) looks along +x: the green cube there fills the centre
    of level view 12 + 3 from the skyboxes, with a pose turned by 37 deg and leaned by 2, so
    a face order or pose-frame mistake would show the wrong cube or none."""
    h = _compass_house()
    R = write.skybox_rotation(math.radians(37.0), 0.4, math.radians(2.0))
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = R, (4.0, 4.0, 1.5)
    pano = h.viewpoints[0].viewpoint
    write.write_skyboxes(h, {pano: pose}, tmp_path, face_size=128)
    out = sb.SkyboxRenderer(64, 48).render(sb.read_skybox(tmp_path, h.scan, pano), R)
    centre = lambda view: out["rgb"][view, 20:28, 28:36].reshape(-1, 3).mean(0)  # noqa: E731
    expected = {12: 0, 15: 1, 18: 2, 21: 3}  # level views at headings 0, 90, 180, 270 -> the cubes in order
    hues = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]]) / np.array([1, 1, 1, 2 ** 0.5])[:, None]
    for view, k in expected.items():
        c = centre(view)
        assert np.argmax(hues @ (c / np.linalg.norm(c))) == k, (view, c)  # the cube's hue, by cosine
        # the cube's near face is 1.35 m away straight ahead
        assert abs(float(np.median(out["depth"][view, 20:28, 28:36])) - 1.35) < 0.01
    # up and down views see no cube in their centre (ceiling / floor)
    assert np.median(out["depth"][24 + 3, 20:28, 28:36]) > 1.5


# -- bad input ---------------------------------------------------------------------------------

def _scan_dir(root, h):
    return sb.scan_skybox_dir(root, h.scan)


def test_missing_face_is_named(world, tmp_path):
    root = _copy_scan(world, tmp_path)
    h = world["house"]
    pano = h.viewpoints[0].viewpoint
    (_scan_dir(root, h) / f"{pano}_skybox4_sami.jpg").unlink()
    with pytest.raises(InputError, match=rf"{pano}_skybox4_sami.jpg.*face 4 of 6.*missing"):
        sb.read_skybox(root, h.scan, pano)
    with pytest.raises(InputError, match=rf"{pano}_skybox4_sami.jpg"):
        sb.render_scan(root, h.scan, world["poses"], tmp_path / "views.h5", W, H)
    assert not (tmp_path / "views.h5").exists() and not list(tmp_path.glob(".views.h5*"))


def test_face_of_the_wrong_size_or_mode(world, tmp_path):
    root = _copy_scan(world, tmp_path)
    h = world["house"]
    pano = h.viewpoints[0].viewpoint
    f = _scan_dir(root, h) / f"{pano}_skybox2_sami.jpg"
    Image.new("RGB", (FACE // 2, FACE // 2)).save(f)
    with pytest.raises(InputError, match=rf"_skybox2_sami.jpg.*size.*{FACE} x {FACE}.*got .?{FACE // 2} x {FACE // 2}"):
        sb.read_skybox(root, h.scan, pano)
    Image.new("L", (FACE, FACE)).save(f, "JPEG")
    with pytest.raises(InputError, match=r"_skybox2_sami.jpg.*mode.*RGB.*'L'"):
        sb.read_skybox(root, h.scan, pano)
    with pytest.raises(InputError, match=rf"_skybox0_sami.jpg.*size.*got .?{FACE} x {FACE}"):
        sb.read_skybox(root, h.scan, pano, face_size=1024)  # the release's size, when asked for


def test_depth_strip_of_the_wrong_dtype_or_width(world, tmp_path):
    root = _copy_scan(world, tmp_path)
    h = world["house"]
    pano = h.viewpoints[0].viewpoint
    f = _scan_dir(root, h) / f"{pano}_skybox_depth_small.png"
    Image.fromarray(np.zeros((FACE, 6 * FACE), np.uint8)).save(f)  # 8-bit
    with pytest.raises(InputError, match=r"_skybox_depth_small.png.*mode.*16-bit.*'L'"):
        sb.read_skybox(root, h.scan, pano)
    Image.fromarray(np.zeros((FACE, 6 * FACE, 3), np.uint8)).save(f)  # colour
    with pytest.raises(InputError, match=r"_skybox_depth_small.png.*mode.*'RGB'"):
        sb.read_skybox(root, h.scan, pano)
    Image.fromarray(np.zeros((FACE, 5 * FACE), np.uint16)).save(f)  # five faces wide
    with pytest.raises(InputError, match=rf"_skybox_depth_small.png.*size.*6 x height.*got .?{5 * FACE} x {FACE}"):
        sb.read_skybox(root, h.scan, pano)
    with pytest.raises(InputError, match=r"_skybox_depth_small.png"):
        sb.render_scan(root, h.scan, world["poses"], tmp_path / "views.h5", W, H)
    assert not (tmp_path / "views.h5").exists()


def test_small_strip_of_the_wrong_width(world, tmp_path):
    root = _copy_scan(world, tmp_path)
    h = world["house"]
    pano = h.viewpoints[0].viewpoint
    Image.new("RGB", (4 * FACE, FACE)).save(_scan_dir(root, h) / f"{pano}_skybox_small.jpg")
    with pytest.raises(InputError, match=r"_skybox_small.jpg.*size.*got"):
        sb.read_skybox(root, h.scan, pano, rgb="small")


def test_viewpoint_without_skybox_files_errors_or_is_counted(world, direct, tmp_path):
    root = _copy_scan(world, tmp_path)
    h = world["house"]
    gone = h.viewpoints[2].viewpoint
    for f in _scan_dir(root, h).glob(f"{gone}_*"):
        f.unlink()
    h5 = tmp_path / "views.h5"
    h5.write_bytes(b"an older complete file")
    with pytest.raises(InputError, match=rf"{h.scan}/matterport_skybox_images.*{gone}.*skybox files.*missing = skip"):
        sb.render_scan(root, h.scan, world["poses"], h5, W, H)
    assert h5.read_bytes() == b"an older complete file"  # nothing half-written over it
    _, stats = sb.render_scan(root, h.scan, world["poses"], h5, W, H, missing="skip")
    assert stats["skipped"] == [gone] and stats["rendered"] == len(world["poses"]) - 1
    with h5py.File(h5) as f:
        assert gone not in f and len(f) == len(world["poses"]) - 1


def test_missing_depth_strip_is_an_error_unless_depth_is_optional(world, tmp_path):
    root = _copy_scan(world, tmp_path)
    h = world["house"]
    pano = h.viewpoints[0].viewpoint
    (_scan_dir(root, h) / f"{pano}_skybox_depth_small.png").unlink()
    with pytest.raises(InputError, match=rf"{pano}_skybox_depth_small.png.*depth skybox.*missing"):
        sb.render_scan(root, h.scan, world["poses"], tmp_path / "views.h5", W, H)
    _, stats = sb.render_scan(root, h.scan, world["poses"], tmp_path / "views.h5", W, H, require_depth=False)
    assert stats["no_depth"] == 1
    v = read_views(tmp_path / "views.h5", pano)
    assert (v["depth"] == 0).all() and not v["attrs"]["has_depth"]


def test_non_rigid_pose_is_refused(tmp_path):
    h = _compass_house()
    recs = write.connectivity_records(h, np.random.default_rng(0))
    recs[0]["pose"][0] *= 2.0  # a scaled axis
    f = tmp_path / "c_connectivity.json"
    f.write_text(json.dumps(recs))
    with pytest.raises(InputError, match=r"c_connectivity.json.*record c+.*pose.*rigid"):
        sb.load_poses(f)


# -- the stage -----------------------------------------------------------------------------------

@pytest.mark.slow
def test_render_views_source_skybox_on_a_tiny_world(tmp_path):
    """``[RenderViews] source = skybox`` on the embedded world: WriteSkyboxes writes the
    Matterport layout, RenderViews renders the same views.h5 + manifest from it (a downstream
    stage's shard, built with scan/width/height only, is the same task), and the skybox
    views match the direct renders."""
    from pipeline_env import TINY_WORLD, luigi_cmd, write_cfg
    import pandas as pd

    cfg = TINY_WORLD.replace("[RenderViews]", "[RenderViews]\nsource = skybox") + "\n[WriteSkyboxes]\nface_size = 96\n"
    write_cfg(tmp_path, cfg)
    luigi_cmd(tmp_path, "RenderViews")
    art = tmp_path / "artifacts" / "synthetic"
    q = json.loads((art / "render" / "skybox_quality.json").read_text())
    assert q["skipped_viewpoints"] == 0 and q["viewpoints"] > 0
    assert q["psnr_mean"] >= 30.0 and q["depth_rel_median"] < 0.01
    views = pd.read_parquet(art / "render" / "views.parquet")
    scan = views["scan"].iloc[0]
    assert list((art / "skybox_shards" / scan / scan / sb.SKYBOX_SUBDIR).glob("*_skybox3_sami.jpg"))
    v = read_views(art / views["h5"].iloc[0], views["viewpoint"].iloc[0])
    assert v["rgb"].shape == (36, 24, 32, 3) and v["attrs"]["source"] == "skybox"
    assert (v["instance"] >= -1).all() and (v["instance"] > 0).any()  # ground truth, ray-cast
    p = luigi_cmd(tmp_path, "RenderViews")
    assert "ran successfully" not in p.stdout + p.stderr  # complete: nothing reruns


def test_real_connectivity_poses_orient_the_faces():
    """The real pose of 17DRP5sb8fy's first viewpoint (a camera frame turned by -159 deg and
    leaned by ~1 deg): with each face a flat colour, the centre of every one of the 36 views
    shows the face whose centre direction, R @ FACE_AXES[k] @ (0, 0, 1) in the world, is
    closest to the view's centre ray (cos e sin h, cos e cos h, sin e)."""
    conn = REPO.parent / "shared" / "data" / "connectivity" / "17DRP5sb8fy_connectivity.json"
    if not conn.is_file():
        pytest.skip("../shared/data/connectivity not present")
    poses = sb.load_poses(conn)
    R = poses["10c252c90fa24ef3b698c6f54d984c5c"][:3, :3]
    palette = np.array([[250, 250, 250], [200, 0, 0], [0, 200, 0], [0, 0, 200], [200, 200, 0], [20, 20, 20]], np.uint8)
    n = 32
    strip = np.concatenate([np.broadcast_to(palette[k], (n, n, 3)) for k in range(6)], axis=1)
    out = sb.SkyboxRenderer(32, 24).render(sb.Skybox(np.ascontiguousarray(strip), None), R)
    h, e = camera.view_angles()
    centre_ray = np.stack([np.cos(e) * np.sin(h), np.cos(e) * np.cos(h), np.sin(e)], axis=1)
    face_dirs = (R @ sb.FACE_AXES[:, :, 2].T).T  # (6, 3) world directions of the face centres
    want = np.argmax(centre_ray @ face_dirs.T, axis=1)
    got = out["rgb"][:, 12, 16]  # the pixel just below-right of the optical axis
    np.testing.assert_array_equal(got, palette[want])
    assert len(set(want[12:24].tolist())) == 4  # a full turn passes all four side faces


@pytest.mark.slow
def test_render_views_on_real_data_layout(world, direct, tmp_path):
    """``[dataset] name = r2r`` with ``skybox_dir`` at a Matterport-style download: RenderViews
    lists the scans from the connectivity folder, reads the poses there and writes views.h5 +
    the index, no embedded world involved (instance unknown: -1)."""
    from pipeline_env import luigi_cmd, write_cfg
    import pandas as pd

    data = tmp_path / "data"
    (data / "connectivity").mkdir(parents=True)
    scan = world["house"].scan
    shutil.copy(world["conn"], data / "connectivity" / world["conn"].name)
    (data / "connectivity" / "scans.txt").write_text(f"{scan}\n")
    write_cfg(tmp_path, f"[dataset]\nname = r2r\ndata_dir = {data}\n[RenderViews]\nsource = skybox\n"
                        f"skybox_dir = {world['skybox_dir']}\nwidth = {W}\nheight = {H}\n")
    luigi_cmd(tmp_path, "RenderViews")
    art = tmp_path / "artifacts" / "r2r"
    views = pd.read_parquet(art / "render" / "views.parquet")
    assert sorted(views["viewpoint"]) == sorted(world["poses"]) and set(views["scan"]) == {scan}
    pano = views["viewpoint"].iloc[0]
    v = read_views(art / views["h5"].iloc[0], pano)
    assert (v["instance"] == -1).all()
    assert sb.compare_views(v, direct[pano])["psnr"] >= 30.0
    assert json.loads((art / "render" / "skybox_quality.json").read_text())["skipped_viewpoints"] == 0


@pytest.mark.slow
def test_detector_and_lifting_on_real_data_layout(world, tmp_path):
    """A user's own views: ``[dataset] name = r2r``, views rendered from the skyboxes, then
    ``PrecomputeBoxes`` with a detector checkpoint given by path and ``LiftBoxes`` with the
    views' depth, no embedded world anywhere: detections on every viewpoint, lifted objects
    with positions, no ground truth (empty table, gt_object_id -1), quality files that say so."""
    from pipeline_env import luigi_cmd, write_cfg
    import pandas as pd
    import torch

    from pipeline.perception.detection import BACKGROUND, build_detector, build_kwargs, save_detector

    data = tmp_path / "data"
    (data / "connectivity").mkdir(parents=True)
    (data / "R2R").mkdir()
    scan = world["house"].scan
    shutil.copy(world["conn"], data / "connectivity" / world["conn"].name)
    (data / "connectivity" / "scans.txt").write_text(f"{scan}\n")
    vps = sorted(world["poses"])
    (data / "R2R" / "R2R_val_seen.json").write_text(json.dumps([{
        "distance": 2.0, "scan": scan, "path_id": 1, "path": vps[:2], "heading": 0.0,
        "instructions": ["walk past the table and stop by the chair ."]}]))
    names = [BACKGROUND, "chair", "table"]
    build = build_kwargs(len(names), min_size=120, max_size=160)
    torch.manual_seed(0)
    ckpt = save_detector(build_detector(**build), tmp_path / "detector.pt", names, build)
    write_cfg(tmp_path, f"[dataset]\nname = r2r\ndata_dir = {data}\n[ImportDataset]\nsplits = [\"val_seen\"]\n"
                        f"check_hops = false\n[RenderViews]\nsource = skybox\nskybox_dir = {world['skybox_dir']}\n"
                        f"width = {W}\nheight = {H}\n[PrecomputeBoxes]\nbackend = detector\ncheckpoint = {ckpt}\n"
                        "score_threshold = 0.0\n")
    luigi_cmd(tmp_path, "LiftBoxes")
    luigi_cmd(tmp_path, "PrecomputeBoxes")  # the merged table (LiftBoxes reads the shards)
    art = tmp_path / "artifacts" / "r2r"
    det = pd.read_parquet(art / "boxes" / "detections.parquet")
    assert sorted(det["viewpoint"].unique()) == vps and set(det["class_name"]) <= {"chair", "table"}
    assert len(pd.read_parquet(art / "boxes" / "ground_truth_boxes.parquet")) == 0
    q = json.loads((art / "boxes" / "quality.json").read_text())
    assert q["ground_truth"] is None and q["detections"] == len(det) and q["views"] == 36 * len(vps)
    obj = pd.read_parquet(art / "lift" / "objects3d.parquet")
    assert len(obj) == len(det) and (obj["gt_object_id"] == -1).all() and obj["valid"].astype(bool).any()
    ok = obj[obj["valid"].astype(bool)]
    assert np.isfinite(ok[["distance", "pos_x", "pos_y", "pos_z"]].to_numpy(float)).all()
    assert json.loads((art / "lift" / "quality.json").read_text())["ground_truth"] is None
    # backend = detector on real views without a checkpoint: TrainDetector has no real images
    write_cfg(tmp_path, f"[dataset]\nname = r2r\ndata_dir = {data}\nroot = {tmp_path / 'other'}\n"
                        f"[RenderViews]\nsource = skybox\nskybox_dir = {world['skybox_dir']}\n"
                        "[PrecomputeBoxes]\nbackend = detector\n")
    p = luigi_cmd(tmp_path, "PrecomputeBoxes", check=False)
    assert p.returncode != 0 and "needs checkpoint" in p.stdout + p.stderr
