"""The embedded world's generator and writers: determinism, geometry, graphs, paths, instructions."""
from __future__ import annotations

import ast
import dataclasses
import json
import math
import re
from pathlib import Path

import networkx as nx
import numpy as np
import pandas as pd
import pytest

from pipeline.world.generate import (WorldConfig, WorldConfigError, generate_house, heading_of, house_rng,
                                     random_scan_id)
from pipeline.world.house import CAMERA_HEIGHT, Box, House, Obj, Room, Viewpoint, house_to_dict
from pipeline.world.instructions import InstructionWriter, tokenize, wrap
from pipeline.world.catalogue import CLASSES, FLAT_HEIGHT, ROOM_TEMPLATES, check_vocab, vocab_names
from pipeline.world.write import WorldFileError, load_house, load_world_summary, write_world

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
VOCAB = DATA / "genome" / "objects_vocab.txt"

TINY = WorldConfig(seed=3, n_train_houses=2, n_unseen_houses=1, n_test_houses=1, rooms_per_house=(4, 6),
                   viewpoints_per_house=(20, 26), train_paths_per_house=15, val_seen_paths_per_house=5,
                   val_unseen_paths_per_house=10, test_paths_per_house=10)
SPLITS = ("train", "val_seen", "val_unseen", "test")


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("world")
    write_world(TINY, out)
    return out


@pytest.fixture(scope="module")
def houses(world) -> dict[str, House]:
    scans = (world / "connectivity" / "scans.txt").read_text().split()
    return {s: load_house(world, s) for s in scans}


@pytest.fixture(scope="module")
def records(world) -> dict[str, list[dict]]:
    return {s: json.loads((world / "FGR2R" / f"FGR2R_{s}.json").read_text()) for s in SPLITS}


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------- determinism, config

def test_same_config_gives_identical_bytes(world, tmp_path):
    progress = []
    write_world(TINY, tmp_path, progress=lambda done, total: progress.append((done, total)))
    a, b = _files(world), _files(tmp_path)
    assert sorted(a) == sorted(b)
    assert [k for k in a if a[k] != b[k]] == []
    assert progress == [(i + 1, 4) for i in range(4)]


def test_seed_changes_the_world(houses):
    other = dataclasses.replace(TINY, seed=4)
    rng = house_rng(other, "seen", 0, 0)
    h = generate_house(rng, random_scan_id(rng), other)
    assert h.scan not in houses
    first = next(iter(houses.values()))
    assert [v.x for v in h.viewpoints] != [v.x for v in first.viewpoints]


def test_config_errors_name_the_field():
    with pytest.raises(WorldConfigError, match="rooms_per_house"):
        WorldConfig(rooms_per_house=(6, 3))
    with pytest.raises(WorldConfigError, match="n_train_houses"):
        WorldConfig(n_train_houses=-1)
    big = WorldConfig.large()
    assert big.n_train_houses > TINY.n_train_houses and WorldConfig.from_dict(big.to_dict()) == big


def test_summary_and_stale_files(world, tmp_path):
    s = load_world_summary(world)
    assert s["houses"] == 4 and s["paths"]["train"] > 0
    assert s["instructions"]["train"] == 3 * s["paths"]["train"]
    for rel in s["files"]:
        assert (world / rel).is_file(), rel
    # a smaller world written over a bigger one leaves no houses of the bigger one behind
    write_world(TINY, tmp_path)
    small = dataclasses.replace(TINY, n_train_houses=1)
    write_world(small, tmp_path)
    scans = set((tmp_path / "connectivity" / "scans.txt").read_text().split())
    assert {p.name.split("_")[0] for p in (tmp_path / "connectivity").glob("*_connectivity.json")} == scans
    assert {p.stem for p in (tmp_path / "houses").glob("*.json")} == scans
    assert not list(tmp_path.rglob("*.tmp"))


def test_load_house_errors(world, tmp_path):
    with pytest.raises(FileNotFoundError, match="nosuchscan"):
        load_house(world, "nosuchscan")
    (tmp_path / "houses").mkdir()
    (tmp_path / "houses" / "abc.json").write_text('{"scan": "abc", "rooms": []}')
    with pytest.raises(WorldFileError, match="doors"):
        load_house(tmp_path, "abc")


# ----------------------------------------------------------------------------- ids and vocabulary

def test_ids(houses, records):
    for scan, h in houses.items():
        assert re.fullmatch(r"[A-Za-z0-9]{11}", scan)
        ids = [v.viewpoint for v in h.viewpoints]
        assert all(re.fullmatch(r"[0-9a-f]{32}", i) for i in ids) and len(set(ids)) == len(ids)
        assert [o.object_id for o in h.objects] == list(range(1, len(h.objects) + 1))
    pids = [r["path_id"] for s in SPLITS for r in records[s]]
    assert len(set(pids)) == len(pids)


def test_catalogue_is_consistent():
    for room, items in ROOM_TEMPLATES.items():
        placed = set()
        for it in items:
            assert it.cls in CLASSES, (room, it.cls)
            assert it.parent is None or it.parent in placed, (room, it)
            placed.add(it.cls)


@pytest.mark.skipif(not VOCAB.is_file(), reason="shared Visual Genome vocabulary not present")
def test_every_class_is_a_visual_genome_name(houses):
    names = set(vocab_names(VOCAB))
    check_vocab(VOCAB)
    used = {o.class_name for h in houses.values() for o in h.objects}
    assert used <= names and len(used) >= 20


def test_class_colours_are_distinct(houses):
    from pipeline.world.catalogue import CLASS_COLORS
    cols = np.array(list(CLASS_COLORS.values()), float)
    d = np.sqrt(((cols[:, None] - cols[None]) ** 2).sum(-1))
    np.fill_diagonal(d, np.inf)
    assert d.min() > 20  # channels; every pair differs visibly
    for h in houses.values():
        for o in h.objects:
            assert np.abs(np.array(o.color) - CLASS_COLORS[o.class_name]).max() <= TINY.color_jitter


# ----------------------------------------------------------------------------- geometry

def _lo_hi(b: Box):
    return np.array(b.lo), np.array(b.hi)


def test_no_object_overlaps_and_supports_hold(houses):
    for h in houses.values():
        lo = np.array([o.box.lo for o in h.objects])
        hi = np.array([o.box.hi for o in h.objects])
        ov = (np.minimum(hi[:, None], hi[None]) - np.maximum(lo[:, None], lo[None]) > 1e-6).all(-1)
        np.fill_diagonal(ov, False)
        assert not ov.any(), [(h.objects[i].class_name, h.objects[j].class_name) for i, j in zip(*np.nonzero(ov))]
        by_id = {o.object_id: o for o in h.objects}
        n_sup = 0
        for o in h.objects:
            olo, ohi = _lo_hi(o.box)
            room = h.room(o.room_id)
            assert room.x0 < olo[0] and ohi[0] < room.x1 and room.y0 < olo[1] and ohi[1] < room.y1, o
            if o.supported_by is None:
                continue
            n_sup += 1
            p = by_id[o.supported_by]
            plo, phi = _lo_hi(p.box)
            assert abs(olo[2] - phi[2]) < 1e-6, (o.class_name, p.class_name)
            assert (olo[:2] >= plo[:2] - 1e-6).all() and (ohi[:2] <= phi[:2] + 1e-6).all()
            assert p.room_id == o.room_id
        assert n_sup >= 3


def test_rooms_share_walls_and_doors_cut_gaps(houses):
    for h in houses.values():
        area = sum((r.x1 - r.x0) * (r.y1 - r.y0) for r in h.rooms)
        xs = [r.x0 for r in h.rooms] + [r.x1 for r in h.rooms]
        ys = [r.y0 for r in h.rooms] + [r.y1 for r in h.rooms]
        assert area == pytest.approx((max(xs) - min(xs)) * (max(ys) - min(ys)))  # a partition
        g = nx.Graph()
        g.add_nodes_from(r.room_id for r in h.rooms)
        g.add_edges_from((d.room_a, d.room_b) for d in h.doors)
        assert nx.is_connected(g)
        low = [w for w in h.walls if w.lo[2] < 1.0]
        for w in h.walls:
            assert min(w.extent[:2]) == TINY.wall_thickness and w.hi[2] == pytest.approx(2.6)
        for d in h.doors:
            # the doorway is open below the lintel, and walls stand on both sides of it
            along = np.array([1.0, 0.0]) if d.axis == "x" else np.array([0.0, 1.0])
            c = np.array([d.x, d.y])
            gap = c + np.linspace(-0.45, 0.45, 19)[:, None] * d.width * along
            assert not _inside_any(gap, low).any(), d
            jambs = c + np.array([[-1], [1]]) * (d.width / 2 + 0.05) * along
            assert _inside_any(jambs, low).all(), d
        assert "kitchen" in {r.type for r in h.rooms}


def _inside_any(pts: np.ndarray, boxes: list[Box]) -> np.ndarray:
    if not boxes:
        return np.zeros(len(pts), bool)
    lo = np.array([b.lo[:2] for b in boxes])
    hi = np.array([b.hi[:2] for b in boxes])
    return ((pts[:, None] > lo[None] + 1e-9) & (pts[:, None] < hi[None] - 1e-9)).all(-1).any(1)


def test_viewpoints_are_free_and_graph_is_connected(houses):
    for h in houses.values():
        xy = np.array([(v.x, v.y) for v in h.viewpoints])
        assert all(v.z == CAMERA_HEIGHT for v in h.viewpoints)
        low_walls = [w for w in h.walls if w.lo[2] < CAMERA_HEIGHT]
        assert not _inside_any(xy, low_walls).any()
        standing = [o.box for o in h.objects if o.box.extent[2] > FLAT_HEIGHT and o.box.lo[2] < CAMERA_HEIGHT]
        assert not _inside_any(xy, standing).any()
        for v in h.viewpoints:
            r = h.room(v.room_id)
            if v.kind == "room":
                m = min(v.x - r.x0, r.x1 - v.x, v.y - r.y0, r.y1 - v.y)
                assert m >= 0.5 + TINY.wall_thickness / 2 - 1e-6, v
            else:
                assert any(abs(d.x - v.x) < 1e-6 and abs(d.y - v.y) < 1e-6 for d in h.doors)
        assert sum(v.kind == "door" for v in h.viewpoints) == len(h.doors)
        g = nx.Graph()
        g.add_nodes_from(range(len(xy)))
        g.add_edges_from(h.edges)
        assert nx.is_connected(g)
        # every edge: short, and its straight line crosses no wall and no tall furniture
        tall = [o.box for o in h.objects if o.supported_by is None and o.box.hi[2] >= 1.2 and o.box.lo[2] < 0.01]
        for a, b in h.edges:
            assert math.dist(xy[a], xy[b]) <= TINY.max_edge_distance + 1e-9
            t = np.linspace(0, 1, int(math.dist(xy[a], xy[b]) / 0.01) + 2)[:, None]
            line = xy[a] + t * (xy[b] - xy[a])
            assert not _inside_any(line, low_walls).any(), (a, b)
            assert not _inside_any(line, tall).any(), (a, b)


def test_connectivity_files_match_houses(world, houses):
    for scan, h in houses.items():
        conn = json.loads((world / "connectivity" / f"{scan}_connectivity.json").read_text())
        assert [c["image_id"] for c in conn] == [v.viewpoint for v in h.viewpoints]
        unob = np.array([c["unobstructed"] for c in conn])
        vis = np.array([c["visible"] for c in conn])
        assert (unob == unob.T).all() and not unob.diagonal().any()
        assert (vis >= unob).all() and vis.sum() > unob.sum()
        assert {tuple(e) for e in np.argwhere(np.triu(unob))} == {tuple(e) for e in h.edges}
        for c, v in zip(conn, h.viewpoints):
            assert len(c["pose"]) == 16 and c["included"] is True and c["height"] == CAMERA_HEIGHT
            assert (c["pose"][3], c["pose"][7], c["pose"][11]) == (v.x, v.y, v.z)
            assert c["pose"][12:] == [0, 0, 0, 1]
            rot = np.array(c["pose"]).reshape(4, 4)[:3, :3]
            assert np.allclose(rot @ rot.T, np.eye(3), atol=1e-5)


def test_ground_truth_tables(world, houses):
    gt = world / "ground_truth"
    obj = pd.read_parquet(gt / "objects.parquet")
    assert list(obj.columns) == ["scan", "object_id", "class_name", "room_id", "cx", "cy", "cz", "ex", "ey", "ez",
                                 "supported_by"]
    assert len(obj) == sum(len(h.objects) for h in houses.values())
    rooms = pd.read_parquet(gt / "rooms.parquet")
    assert list(rooms.columns) == ["scan", "room_id", "type", "x0", "y0", "x1", "y1"]
    vr = pd.read_parquet(gt / "viewpoint_rooms.parquet")
    assert list(vr.columns) == ["scan", "viewpoint", "room_id", "room"]
    merged = vr.merge(rooms, on=["scan", "room_id"])
    assert len(merged) == len(vr) and (merged["room"] == merged["type"]).all()
    h = next(iter(houses.values()))
    row = obj[obj.scan == h.scan].iloc[0]
    o = h.objects[0]
    assert (row.cx, row.ey, row.class_name) == (o.box.center[0], o.box.extent[1], o.class_name)
    import pyarrow.parquet as pq
    assert b"world_config" in pq.read_schema(gt / "objects.parquet").metadata


def test_house_json_round_trip(world):
    rng = house_rng(TINY, "seen", 0, 0)
    h = generate_house(rng, random_scan_id(rng), TINY)
    assert house_to_dict(load_house(world, h.scan)) == house_to_dict(h)


# ----------------------------------------------------------------------------- paths and splits

def test_paths_follow_edges_and_are_shortest(records, houses):
    for split in SPLITS:
        assert records[split], split
        for r in records[split]:
            h = houses[r["scan"]]
            idx = {v.viewpoint: k for k, v in enumerate(h.viewpoints)}
            g = nx.Graph()
            for a, b in h.edges:
                g.add_edge(a, b, weight=math.dist((h.viewpoints[a].x, h.viewpoints[a].y),
                                                  (h.viewpoints[b].x, h.viewpoints[b].y)))
            p = [idx[v] for v in r["path"]]
            assert 4 <= len(p) <= 7
            assert all(g.has_edge(a, b) for a, b in zip(p, p[1:]))
            length = sum(g[a][b]["weight"] for a, b in zip(p, p[1:]))
            assert abs(length - r["distance"]) <= 0.006 and 5 <= length <= 20
            assert length == pytest.approx(nx.dijkstra_path_length(g, p[0], p[-1]), abs=1e-9)
            assert 0 <= r["heading"] < 2 * math.pi


def test_splits_like_r2r(records, world):
    scans = {s: {r["scan"] for r in records[s]} for s in SPLITS}
    assert scans["train"] == scans["val_seen"]
    assert not scans["val_unseen"] & scans["train"] and not scans["test"] & scans["train"]
    assert not scans["test"] & scans["val_unseen"]
    ends = lambda s: {frozenset((r["path"][0], r["path"][-1])) for r in records[s]}
    assert not ends("train") & ends("val_seen")
    # R2R files carry exactly the R2R fields, and the same paths as FGR2R
    for s in SPLITS:
        r2r = json.loads((world / "R2R" / f"R2R_{s}.json").read_text())
        assert all(set(r) == {"distance", "scan", "path_id", "path", "heading", "instructions"} for r in r2r)
        assert [r["path_id"] for r in r2r] == [r["path_id"] for r in records[s]]


# ----------------------------------------------------------------------------- instructions

def test_instructions_sub_instructions_and_chunk_views(records):
    for split in SPLITS:
        for r in records[split]:
            n = len(r["path"])
            texts = r["instructions"]
            assert len(texts) == 3 and len(set(texts)) == 3
            subs = ast.literal_eval(r["new_instructions"])
            assert isinstance(r["new_instructions"], str) and len(subs) == 3 == len(r["chunk_view"])
            for text, sub, view in zip(texts, subs, r["chunk_view"]):
                words = re.findall(r"[a-z0-9]+", text.lower())
                assert [t for s in sub for t in s] == words == tokenize(text)
                assert len(sub) == len(view) >= 2 and all(sub)
                a = [v[0] for v in view]
                b = [v[1] for v in view]
                assert a[0] == 1 and b[-1] == n
                assert all(1 <= x <= y <= n for x, y in view)
                assert all(a[k + 1] in (b[k], b[k] + 1) for k in range(len(view) - 1))
                assert all(b[k] <= b[k + 1] for k in range(len(view) - 1))


def _toy_house(objects=()) -> House:
    """Two rooms side by side (bedroom x<5, kitchen x>5) joined by a door at (5, 5)."""
    from pipeline.world.house import Door
    rooms = [Room(0, "bedroom", 0.0, 0.0, 5.0, 10.0), Room(1, "kitchen", 5.0, 0.0, 10.0, 10.0)]
    vps = [Viewpoint(f"{k:032x}", x, y, CAMERA_HEIGHT, rid, kind) for k, (x, y, rid, kind) in enumerate(
        [(2.0, 1.0, 0, "room"), (2.0, 3.0, 0, "room"), (2.0, 5.0, 0, "room"), (3.5, 5.0, 0, "room"),
         (5.0, 5.0, 1, "door"), (6.5, 5.0, 1, "room"), (8.0, 5.0, 1, "room")])]
    edges = [(k, k + 1) for k in range(6)]
    return House("toyHouse001", rooms, [Door(0, 0, 1, 5.0, 5.0, 0.9, "y")], [], list(objects), vps, edges)


def test_turns_follow_matterport_headings():
    assert heading_of(0.0, 1.0) == pytest.approx(0.0)
    assert heading_of(1.0, 0.0) == pytest.approx(math.pi / 2)   # +x is clockwise from +y: east
    assert heading_of(-1.0, 0.0) == pytest.approx(3 * math.pi / 2)
    assert float(wrap(math.pi / 2 - 0.0)) > 0                     # north -> east is a right turn
    w = InstructionWriter(_toy_house())
    info = w.analyse([0, 1, 2, 3, 4, 5], heading=0.0)
    assert abs(info["turns"][0]) < 1e-9 and info["turns"][2] == pytest.approx(math.pi / 2)
    rng = np.random.default_rng(0)
    for _ in range(20):
        for ins in w.describe(rng, [0, 1, 2, 3, 4, 5], heading=0.0):
            words = tokenize(ins.text)
            assert "right" in words and "left" not in words and "around" not in words, ins.text
        # facing south at the start: the first thing to do is turn around
        first = w.describe(rng, [0, 1, 2], heading=math.pi, n=1)[0]
        assert "around" in first.sub_instructions[0], first.text
        # facing east at the start: +y is to the left
        first = w.describe(rng, [0, 1, 2], heading=math.pi / 2, n=1)[0]
        assert "left" in first.sub_instructions[0] and "right" not in first.sub_instructions[0], first.text


def test_rooms_and_landmarks_come_from_the_geometry():
    oven = Obj(1, "oven", 1, Box((8.0, 6.0, 0.45), (0.76, 0.64, 0.9)), (200, 10, 10))
    bed = Obj(2, "bed", 0, Box((3.2, 4.0, 0.275), (1.0, 2.0, 0.55)), (10, 200, 10))
    w = InstructionWriter(_toy_house([oven, bed]))
    info = w.analyse([1, 2, 3, 4, 5, 6], heading=0.0)
    seqs = [p["seq"] for p in info["pieces"]]
    assert seqs[0] == [0] and seqs[-1] == [1]
    near = {w.groups[g].cls for g, *_ in info["stop"]["near"]}
    assert near == {"oven"}
    passed = {w.groups[g].cls: side for p in info["pieces"] for g, _, side in p["passed"]}
    assert passed.get("bed") == "right"  # walking north past a bed at larger x
    rng = np.random.default_rng(1)
    texts = [ins.text.lower() for _ in range(10) for ins in w.describe(rng, [1, 2, 3, 4, 5, 6], 0.0)]
    assert sum("kitchen" in t for t in texts) >= len(texts) // 3
    assert sum("oven" in t for t in texts) >= len(texts) // 3
    assert not any("bathroom" in t or "fridge" in t or "couch" in t for t in texts)
    assert not any("bed on your left" in t for t in texts)
