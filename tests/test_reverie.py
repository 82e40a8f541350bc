"""REVERIE objects on real R2R (pipeline/perception/reverie.py, the r2r PrecomputeBoxes / LiftBoxes,
ViewFeatures backend=objects, knowledge triples on real objects). Reads ../shared/data."""
from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pytest
from pipeline_env import luigi_config

from pipeline.dataset import connectivity
from pipeline.errors import InputError
from pipeline.knowledge import conceptnet, glove, triples
from pipeline.perception import camera, reverie

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
BBOX = DATA / "REVERIE" / "BBox"
OBJPOS = DATA / "REVERIE" / "objpos.json"
MAPPING = DATA / "matterport" / "category_mapping.tsv"
SCANS = ["17DRP5sb8fy", "8194nk5LbLH"]  # a train/val_seen house and a val_unseen house
HALF_HFOV = np.arctan2(reverie.VIEW_W / 2, reverie.FOCAL)

pytestmark = pytest.mark.skipif(not BBOX.is_dir(), reason="../shared/data/REVERIE not present")


@pytest.fixture(scope="module")
def graph():
    vps, _ = connectivity.read_connectivity(DATA / "connectivity", SCANS)
    return vps


@pytest.fixture(scope="module")
def mapping():
    return reverie.read_category_mapping(MAPPING)


@pytest.fixture(scope="module")
def real(graph, mapping):
    """detections + objects3d of the two scans, read the way the stage shards read them."""
    objpos = reverie.read_objpos(OBJPOS, SCANS)
    dets, objs, counts = [], [], []
    for s in SCANS:
        boxes, c = reverie.read_scan_boxes(BBOX, s, graph[graph.scan == s])
        det, c2 = reverie.to_detections(boxes, mapping)
        obj, c3 = reverie.lift(det, graph, objpos)
        dets.append(det)
        objs.append(obj)
        counts.append({**c, **c2, **c3})
    return pd.concat(dets, ignore_index=True), pd.concat(objs, ignore_index=True), counts


# ----------------------------------------------------------------------------- real data

def test_detections_are_canonical(real, graph, mapping):
    det, _, counts = real
    canonical = ["scan", "viewpoint", "view", "det", "class_id", "class_name", "score", "x1", "y1", "x2", "y2", "roi_row"]
    assert set(canonical + ["object_id", "raw_name", "mpcat40", "source"]) <= set(det.columns)
    assert (det["score"] == 1).all() and (det["source"] == "reverie").all()
    assert det["view"].between(0, 35).all()
    assert (det["x1"] >= 0).all() and (det["x2"] <= 640).all() and (det["y1"] >= 0).all() and (det["y2"] <= 480).all()
    assert ((det["x2"] > det["x1"]) & (det["y2"] > det["y1"])).all()
    # every viewpoint of the two graphs has its file; the counts add up
    c = counts[0]
    assert c["files"] == (graph[graph.scan == SCANS[0]]["included"]).sum() and c["viewpoints_without_file"] == 0
    assert c["boxes"] == c["detections"] + c["boxes_beyond_top_k"] + c["boxes_unmapped"] + c["boxes_outside_view"]
    # classes through the mapping: raw '#' names resolved, raw name and mpcat40 kept
    bc = det[det["raw_name"] == "bath#cabinet"]
    assert len(bc) and (bc["class_name"] == mapping.loc["bath cabinet", "category"]).all()
    assert (bc["mpcat40"] == mapping.loc["bath cabinet", "mpcat40"]).all()
    assert not det["class_name"].str.contains("#").any()
    # ROI rows are the per-viewpoint order of the table
    assert (det.groupby(["scan", "viewpoint"]).cumcount() == det["roi_row"]).all()


def test_top_k_by_area_with_ties_by_object_id(real, mapping):
    det, _, _ = real
    per_view = det.groupby(["scan", "viewpoint", "view"])
    assert per_view.size().max() == reverie.TOP_K
    # within a view det ranks by area (descending) then object id
    for _, g in list(per_view)[:200]:
        assert (np.diff(g["area"].to_numpy()) <= 0).all()
        assert (g["det"].to_numpy() == np.arange(len(g))).all()
    # the rule on a constructed view: 8 boxes, two area ties across the cut at K = 6
    areas = [100, 400, 400, 900, 50, 400, 30, 400]  # ids 0..7
    boxes = pd.DataFrame({"scan": "s", "viewpoint": "v", "object_id": np.arange(8, dtype=np.int64),
                          "raw_name": "chair", "view": 13, "x": 10.0, "y": 10.0,
                          "w": np.asarray(areas, float) / 10, "h": 10.0})
    d, c = reverie.to_detections(boxes, mapping, top_k=6)
    assert d["object_id"].tolist() == [3, 1, 2, 5, 7, 0]
    assert c["boxes_beyond_top_k"] == 2


def test_one_object_keeps_one_id_and_one_geometry_across_views(real):
    _, obj, _ = real
    multi = obj.groupby(["scan", "viewpoint", "object_id"]).filter(lambda g: len(g) > 1)
    assert len(multi) > 100
    g = multi.groupby(["scan", "viewpoint", "object_id"])
    for col in ("class_name", "distance", "heading", "elevation", "size", "extent_x", "extent_z", "object_group"):
        assert (g[col].nunique() == 1).all(), col
    assert (obj["object_group"] == obj["object_id"]).all()
    assert obj["size_estimated"].all() and (obj["n_points"] == 0).all()
    # one id is one centre: from two viewpoints the centre (camera + pos) is the same point


def test_headings_match_the_view_index_of_the_box(real):
    _, obj, _ = real
    o = obj[obj["valid"]]
    dh, de = reverie.centre_box_offsets(o)
    whole = ~o["truncated"].to_numpy()
    assert whole.sum() > 300
    # the objpos centre falls on its (uncut) box: both conventions agree to a few degrees
    assert np.median(np.abs(np.degrees(dh[whole]))) < 3.0
    assert np.median(np.abs(np.degrees(de[whole]))) < 3.0
    # and lies inside the horizontal field of view of the box's view (heading = 30 deg x (view mod 12))
    vh = np.deg2rad((o["view"].to_numpy() % 12) * 30.0)
    rel = camera.wrap_angle(o["heading"].to_numpy() - vh)
    np.testing.assert_allclose(rel, o["rel_heading"].to_numpy(), atol=1e-9)
    inside = np.abs(rel[whole]) <= HALF_HFOV + np.deg2rad(5)
    assert inside.mean() > 0.95
    # control: the neighbouring view index (one 30-degree step) would not agree
    dh_off, _ = reverie.centre_box_offsets(o.assign(view=(o["view"] // 12) * 12 + (o["view"] % 12 + 1) % 12))
    assert np.median(np.abs(np.degrees(dh_off[whole]))) > 25
    # elevation row: down views see centres below the camera, up views above
    row = o["view"].to_numpy() // 12
    assert np.median(o["elevation"].to_numpy()[row == 0]) < 0 < np.median(o["elevation"].to_numpy()[row == 2])


def test_geometry_is_from_objpos_and_the_camera(real, graph):
    _, obj, _ = real
    objpos = reverie.read_objpos(OBJPOS, SCANS)
    r = obj.iloc[len(obj) // 3]
    ids, pos = objpos[r["scan"]]
    c = pos[np.searchsorted(ids, r["object_id"])]
    v = graph[(graph.scan == r["scan"]) & (graph.viewpoint == r["viewpoint"])].iloc[0]
    d = c - np.array([v.x, v.y, v.z])
    np.testing.assert_allclose([r.pos_x, r.pos_y, r.pos_z], d)
    assert r.distance == pytest.approx(np.linalg.norm(d))
    assert r.heading == pytest.approx(np.mod(np.arctan2(d[0], d[1]), 2 * np.pi))
    assert obj["distance"].median() < 2.0  # REVERIE lists objects within about 2 m
    # the estimated size is the box's angular extent at the centre's distance (from the most central view)
    np.testing.assert_allclose(obj["size"], obj["extent_x"] * obj["extent_y"] * obj["extent_z"])
    assert (obj["extent_x"] > 0).all() and (obj["extent_x"] < 2 * obj["distance"] * np.tan(HALF_HFOV) + 1e-9).all()


def test_far_objects_are_derived_where_a_viewpoint_sees_them(graph, mapping):
    scan = SCANS[0]
    vps = graph[graph.scan == scan]
    boxes, _ = reverie.read_scan_boxes(BBOX, scan, vps)
    objpos = reverie.read_objpos(OBJPOS, [scan])
    ids, vis = reverie.read_visibility(DATA / "connectivity" / f"{scan}_connectivity.json")
    far, c = reverie.derive_far_boxes(boxes, mapping, vps, objpos, (ids, vis), 3.0)
    assert c["derived_boxes"] == len(far) > 100 and far["derived"].all()
    listed = set(zip(boxes.viewpoint, boxes.object_id))
    pairs = far[["viewpoint", "object_id"]].drop_duplicates()
    assert len(pairs) == c["derived_pairs"] and not any(p in listed for p in zip(pairs.viewpoint, pairs.object_id))
    # the rule: within the radius, on the camera's storey, and seen through a viewpoint that lists it
    det = reverie.to_detections(pd.concat([boxes.assign(derived=False), far]), mapping, top_k=10 ** 6)[0]
    obj = reverie.lift(det, vps, objpos)[0]
    d = obj[obj.derived]
    assert (d.distance <= 3.0).all() and d.distance.median() > 2.0
    assert ((d.pos_z >= -reverie.FLOOR_BELOW) & (d.pos_z <= reverie.FLOOR_ABOVE)).all()
    col = {v: i for i, v in enumerate(ids)}
    lists_at = boxes.groupby("object_id").viewpoint.agg(set)
    for v, o in list(zip(pairs.viewpoint, pairs.object_id))[:300]:
        assert any(vis[col[v], col[u]] for u in lists_at[o])
    assert (d.source == reverie.DERIVED_SOURCE).all() and (obj[~obj.derived].source == reverie.SOURCE).all()
    # each derived box is drawn where the centre projects, with the size the object has where it is listed
    whole = ~d.truncated.to_numpy()
    dh, de = reverie.centre_box_offsets(d)
    assert np.median(np.abs(np.degrees(dh[whole]))) < 1 and np.median(np.abs(np.degrees(de[whole]))) < 1
    near = obj[~obj.derived & obj.valid].sort_values(["object_id", "distance"]).drop_duplicates("object_id")
    w = d[whole].merge(near[["object_id", "extent_x", "extent_z"]], on="object_id", suffixes=("", "_listed"))
    assert len(w) > 50
    np.testing.assert_allclose(w.extent_x, w.extent_x_listed, rtol=0.02)
    np.testing.assert_allclose(w.extent_z, w.extent_z_listed, rtol=0.02)
    # without sight of a listing viewpoint nothing is derived; radius 0 is off
    none, _ = reverie.derive_far_boxes(boxes, mapping, vps, objpos, (ids, np.zeros_like(vis)), 3.0)
    assert none.empty
    assert reverie.derive_far_boxes(boxes, mapping, vps, objpos, (ids, vis), 0.0)[0].empty


def test_top_k_keeps_reverie_boxes_before_derived_ones(mapping):
    boxes = pd.DataFrame({"scan": "s", "viewpoint": "v", "object_id": np.arange(8, dtype=np.int64),
                          "raw_name": "chair", "view": 13, "x": 10.0, "y": 10.0,
                          "w": [10.0, 50, 20, 30, 40, 60, 70, 80], "h": 10.0,
                          "derived": [False, True, False, True, False, True, True, True]})
    d, c = reverie.to_detections(boxes, mapping, top_k=6)
    assert d["object_id"].tolist() == [4, 2, 0, 7, 6, 5]  # the listed by area, then the derived by area
    assert c["derived_detections"] == 3 and (d.source == np.where(d.derived, reverie.DERIVED_SOURCE, "reverie")).all()


def test_visibility_file_errors_name_file_and_viewpoint(tmp_path):
    f = tmp_path / "s_connectivity.json"
    f.write_text(json.dumps([{"image_id": "a", "visible": [True, False]}, {"image_id": "b", "visible": [True]}]))
    with pytest.raises(InputError, match="s_connectivity.json.*b"):
        reverie.read_visibility(f)


def test_roi_features_and_view_descriptors(real):
    det, _, _ = real
    g = glove.load_glove(vocab=reverie.class_words(det["class_name"].unique()))
    roi = reverie.roi_features(det, g)
    assert roi.shape == (len(det), g.dim + len(reverie.ROI_GEOMETRY)) and np.isfinite(roi).all()
    chairs = det["class_name"].to_numpy() == "chair"
    assert chairs.sum() > 2 and np.ptp(roi[chairs, :g.dim], axis=0).max() == 0  # one embedding per class
    keys = sorted((det["scan"] + "_" + det["viewpoint"]).unique())[:20] + ["nope_nope"]
    x = reverie.view_descriptors(det, g, keys)
    assert set(x) == set(keys) and x["nope_nope"].shape == (36, reverie.N_MPCAT40 + g.dim)
    assert not x["nope_nope"].any()
    k = keys[0]
    dk = det[(det["scan"] + "_" + det["viewpoint"]) == k]
    view = int(dk["view"].iloc[0])
    dv = dk[dk["view"] == view]
    share = dv.groupby("mpcat40_index")["area"].sum() / (640 * 480)
    np.testing.assert_allclose(x[k][view, share.index.to_numpy()], np.minimum(share.to_numpy(), 1), rtol=1e-5)
    empty = sorted(set(range(36)) - set(dk["view"]))
    assert not x[k][empty].any()


# ----------------------------------------------------------------------------- bad input

def _vp_file(scan=SCANS[1]):
    """The first viewpoint of the scan with at least 3 visible objects, one of them in 2+ views."""
    for vp, f in reverie.scan_files(BBOX, scan).items():
        data = json.loads(f.read_text())
        vis = [len(o["visible_pos"]) for o in data[vp].values()]
        if sum(v > 0 for v in vis) >= 3 and max(vis) > 1:
            return vp, data
    raise AssertionError(f"no suitable viewpoint in {scan}")


def _write(tmp: Path, scan: str, vp: str, data) -> Path:
    d = tmp / "BBox"
    d.mkdir(parents=True, exist_ok=True)
    f = d / f"{scan}_{vp}.json"
    f.write_text(json.dumps(data))
    return d


def test_bad_file_name_and_keys(tmp_path, graph):
    vps = graph[graph.scan == SCANS[1]]
    vp, data = _vp_file()
    d = _write(tmp_path, SCANS[1], "0" * 32, {"0" * 32: data[vp]})
    with pytest.raises(InputError) as e:
        reverie.read_scan_boxes(d, SCANS[1], vps)
    assert e.value.file.endswith(f"{SCANS[1]}_{'0' * 32}.json") and e.value.field == "file name"
    d = _write(tmp_path / "keys", SCANS[1], vp, {"0" * 32: data[vp]})
    with pytest.raises(InputError) as e:
        reverie.read_scan_boxes(d, SCANS[1], vps)
    assert e.value.record == "top level" and vp in e.value.expected


@pytest.mark.parametrize("kind,field", [("length", "bbox2d"), ("view", "visible_pos"), ("repeat", "visible_pos"),
                                        ("box", "bbox2d"), ("nan", "bbox2d"), ("id", "object id")])
def test_bad_object_entries_name_file_and_key(tmp_path, graph, kind, field):
    vp, data = _vp_file()
    oid, o = next((k, v) for k, v in data[vp].items() if len(v["visible_pos"]) > 1)
    if kind == "length":
        o["bbox2d"] = o["bbox2d"][:-1]
    elif kind == "view":
        o["visible_pos"][0] = 36
    elif kind == "repeat":
        o["visible_pos"][1] = o["visible_pos"][0]
    elif kind == "box":
        o["bbox2d"][0] = o["bbox2d"][0][:3]
    elif kind == "nan":
        o["bbox2d"][0][2] = float("nan")
    elif kind == "id":
        data[vp]["chair-1"] = data[vp].pop(oid)
        oid = "chair-1"
    d = _write(tmp_path, SCANS[1], vp, data)
    with pytest.raises(InputError) as e:
        reverie.read_scan_boxes(d, SCANS[1], graph[graph.scan == SCANS[1]])
    assert e.value.file.endswith(f"{SCANS[1]}_{vp}.json")
    assert e.value.record == f"{vp}/{oid}" and e.value.field == field


def test_counted_skips(tmp_path, graph, mapping):
    """Box outside the view, partly outside, unmapped raw name, empty visible_pos, object id
    missing from objpos: each counted, nothing else lost."""
    vp, data = _vp_file()
    objs = [(k, v) for k, v in data[vp].items() if v["visible_pos"]]
    (o1, a), (o2, b), (o3, c) = objs[:3]
    a["bbox2d"][0] = [700, 10, 20, 20]          # no pixel inside the 640x480 view
    b["bbox2d"][0] = [-15, 460, 40, 40]          # partly outside: clipped
    c["name"] = "flux#capacitor"                 # not in the mapping
    data[vp]["999999"] = {"name": "chair", "visible_pos": [13], "bbox2d": [[100, 100, 50, 60]]}  # not in objpos
    data[vp]["999998"] = {"name": "chair", "visible_pos": [], "bbox2d": []}
    d = _write(tmp_path, SCANS[1], vp, data)
    vps = graph[graph.scan == SCANS[1]]
    boxes, cnt = reverie.read_scan_boxes(d, SCANS[1], vps)
    det, cnt2 = reverie.to_detections(boxes, mapping, top_k=36)
    obj, cnt3 = reverie.lift(det, vps, reverie.read_objpos(OBJPOS, [SCANS[1]]))
    n_orig = sum(len(v["visible_pos"]) for v in json.loads(reverie.scan_files(BBOX, SCANS[1])[vp].read_text())[vp].values())
    assert cnt["boxes"] == n_orig + 1
    assert cnt["objects_not_visible"] >= 1 and cnt["viewpoints_without_file"] == len(vps) - 1
    assert cnt2["boxes_outside_view"] == 1 and cnt2["boxes_clipped"] == 1
    assert cnt2["boxes_unmapped"] == len(c["visible_pos"]) and cnt2["unmapped_names"] == ["flux#capacitor"]
    assert cnt2["detections"] == cnt["boxes"] - 1 - len(c["visible_pos"])
    clipped = det[(det["object_id"] == int(o2)) & (det["view"] == b["visible_pos"][0])].iloc[0]
    assert (clipped["x1"], clipped["y2"]) == (0, 480)
    assert cnt3["no_position"] == 1
    bad = obj[obj["object_id"] == 999999]
    assert len(bad) == 1 and not bad["valid"].iloc[0] and bad["reason"].iloc[0] == "no_position"
    assert obj.loc[obj["object_id"] != 999999, "valid"].all()


def test_bad_mapping_and_objpos(tmp_path):
    m = tmp_path / "mapping.tsv"
    text = MAPPING.read_text().splitlines()
    m.write_text("\n".join(text + [text[5]]) + "\n")  # a raw label twice
    with pytest.raises(InputError) as e:
        reverie.read_category_mapping(m)
    assert e.value.field == "raw_category"
    p = tmp_path / "objpos.json"
    p.write_text(json.dumps({"s1": {"3": [1.0, 2.0]}}))
    with pytest.raises(InputError) as e:
        reverie.read_objpos(p)
    assert e.value.record == "s1/3"


# ----------------------------------------------------------------------------- triples

def _obj(rows):
    cols = ["view", "det", "class_name", "pos_x", "pos_y", "pos_z"]
    o = pd.DataFrame(rows, columns=cols).assign(scan="s", viewpoint="v", score=1.0, valid=True,
                                                extent_x=0.5, extent_y=0.5, extent_z=0.5, size_estimated=True)
    return o


def test_centre_relations_in_the_view_frame():
    # view 12 looks along +y (heading 0); view 15 along +x (heading 90): the same pair swaps sides
    rows = [(12, 0, "picture", 0.0, 2.0, 1.6), (12, 1, "sofa", 0.2, 1.7, 0.5),
            (12, 2, "lamp", -1.0, 1.8, 0.6), (12, 3, "plant", 0.6, 2.0, 0.5)]
    t = triples.centre_triples(_obj(rows))
    rel = {(a, r, b) for a, r, b in zip(t["subj"], t["rel"], t["obj"])}
    assert ("picture", "above", "sofa") in rel and ("sofa", "below", "picture") in rel
    assert ("lamp", "left of", "sofa") in rel and ("sofa", "right of", "lamp") in rel
    assert ("sofa", "near", "plant") in rel or ("sofa", "left of", "plant") in rel
    assert ("picture", "left of", "sofa") not in rel  # stacked pairs are not side by side
    # seen from view 15 (heading 90, looking along +x): a lamp at y = +1 is on the left
    t = triples.centre_triples(_obj([(15, 0, "lamp", 2.0, 1.0, 0.5), (15, 1, "chair", 2.0, -0.5, 0.5)]))
    rel = {(a, r, b) for a, r, b in zip(t["subj"], t["rel"], t["obj"])}
    assert ("lamp", "left of", "chair") in rel
    # the closest pair of a view is the selected one
    assert (t.loc[t["selected"], "weight"] == t["weight"].max()).all()


def test_triples_on_real_objects(real, graph):
    _, obj, _ = real
    rooms = connectivity.attach_rooms(graph, connectivity.read_room_labels(DATA / "rooms"))
    know = conceptnet.load_knowledge(["shipped"])
    t = triples.all_triples(obj, know, rooms[["scan", "viewpoint", "room"]])
    by = t.groupby("source").size()
    assert by.get("geometry", 0) > 1000 and by.get("conceptnet", 0) > 10 and by.get("room", 0) > 10
    assert set(t.loc[t["source"] == "geometry", "rel"]) <= set(triples.CENTRE_RELATIONS)
    # compound real classes reach ConceptNet through their head noun
    cn = t[t["source"] == "conceptnet"]
    concepts = set(know["subj"]) | set(know["obj"])
    assert (~cn["subj"].isin(concepts) | ~cn["obj"].isin(concepts)).any()
    # one room triple per labelled viewpoint with objects; the object is one seen there
    r = t[t["source"] == "room"]
    assert not r.duplicated(["scan", "viewpoint"]).any()
    seen = set(zip(obj["scan"], obj["viewpoint"], obj["class_name"]))
    assert all((s, v, c) in seen for s, v, c in zip(r["scan"], r["viewpoint"], r["subj"]))


# ----------------------------------------------------------------------------- the stages

def _small_r2r(tmp: Path) -> Path:
    """A data tree of the two scans: their graphs (links) and R2R paths (filtered copies)."""
    data = tmp / "data"
    (data / "connectivity").mkdir(parents=True)
    (data / "R2R").mkdir()
    for s in SCANS:
        os.symlink(DATA / "connectivity" / f"{s}_connectivity.json", data / "connectivity" / f"{s}_connectivity.json")
    (data / "connectivity" / "scans.txt").write_text("\n".join(SCANS) + "\n")
    for sp in ("train", "val_seen", "val_unseen"):
        recs = [r for r in json.loads((DATA / "R2R" / f"R2R_{sp}.json").read_text()) if r["scan"] in SCANS]
        (data / "R2R" / f"R2R_{sp}.json").write_text(json.dumps(recs))
    return data


def _small_r2r_config(tmp: Path, extra: str) -> Path:
    """luigi.cfg of the two-scan r2r tree with REVERIE's boxes; ``extra`` follows [PrecomputeBoxes]."""
    cfg = tmp / "r2r.cfg"
    cfg.write_text(f"[dataset]\nname = r2r\ndata_dir = {_small_r2r(tmp)}\nroot = {tmp / 'artifacts'}\n"
                   f"[PrecomputeBoxes]\nbackend = reverie\nreverie_dir = {DATA / 'REVERIE'}\n"
                   f"category_mapping = {MAPPING}\n" + extra)
    return cfg


@pytest.mark.slow
def test_r2r_boxes_lift_features_and_triples_stages(tmp_path):
    """luigi.build of the r2r PrecomputeBoxes / LiftBoxes / ViewFeatures / KnowledgeTriples on two
    scans: the canonical artifacts, the quality JSONs and what the speakers' provider loads."""
    import luigi

    import tasks  # noqa: F401
    from model.artifacts import ArtifactFeatureProvider
    from tasks.knowledge import KnowledgeTriples
    from tasks.perception import LiftBoxes, PrecomputeBoxes, ViewFeatures

    cfg = _small_r2r_config(tmp_path, "[ViewFeatures]\nbackend = objects\n")
    with luigi_config(cfg):
        ok = luigi.build([PrecomputeBoxes(), LiftBoxes(), ViewFeatures(), KnowledgeTriples()],
                         local_scheduler=True, workers=1, log_level="WARNING")
        assert ok
        root = tmp_path / "artifacts" / "r2r"
        det = pd.read_parquet(root / "boxes" / "detections.parquet")
        obj = pd.read_parquet(root / "lift" / "objects3d.parquet")
        assert set(det["scan"]) == set(SCANS) and len(obj) == len(det)
        q = json.loads((root / "boxes" / "quality.json").read_text())
        assert q["counts"]["detections"] == len(det) and q["counts"]["boxes_unmapped"] == 0
        assert set(q["per_split"]) == {"train", "val_seen", "val_unseen"}
        assert q["per_split"]["val_unseen"]["objects"] > 0 and "on_paths" in q["per_split"]["val_seen"]
        ql = json.loads((root / "lift" / "quality.json").read_text())
        assert ql["no_position"] == 0 and ql["centre_vs_box_deg_whole_boxes"]["heading_median_abs"] < 3
        with h5py.File(root / "view_features" / "features.h5") as f:
            x = f[f"{SCANS[1]}_{det['viewpoint'].iloc[-1]}"][()]
        assert x.shape == (36, 3 + reverie.N_MPCAT40 + 50 + 128) and x[:, 3:3 + reverie.N_MPCAT40].any()
        t = pd.read_parquet(root / "triples" / "triples.parquet")
        assert (t["source"] == "geometry").any() and (t["source"] == "conceptnet").any()
        keys = list(zip(det["scan"], det["viewpoint"]))
        p = ArtifactFeatureProvider(keys, root / "view_features" / "features.h5",
                                    objects3d=root / "lift" / "objects3d.parquet",
                                    roi_h5=root / "boxes" / "roi_features.h5",
                                    view_sem_h5=root / "triples" / "view_sem.h5")
        assert p.has["objects"] and p.has["view_sem"]
        g = p.get(*keys[0])
        assert g["object_mask"].sum() == ((det["scan"] == keys[0][0]) & (det["viewpoint"] == keys[0][1])).sum()
        # a fresh run is complete: nothing reruns
        assert all(t.complete() for t in (PrecomputeBoxes(), LiftBoxes(), ViewFeatures(), KnowledgeTriples()))


def test_r2r_detector_backend_needs_a_checkpoint_and_views(tmp_path):
    """On real R2R the detector runs only on a user's views: without a checkpoint it is refused
    naming the files to use; with one but no skybox download, RenderViews says what to set."""
    import tasks  # noqa: F401
    from tasks.perception import PrecomputeBoxes
    from tasks.world import RenderViews

    cfg = tmp_path / "r2r.cfg"
    cfg.write_text(f"[dataset]\nname = r2r\ndata_dir = {DATA}\nroot = {tmp_path}\n[PrecomputeBoxes]\nbackend = detector\n")
    with luigi_config(cfg):
        with pytest.raises(ValueError, match="needs checkpoint = <file>"):
            PrecomputeBoxes().upstream()
        with pytest.raises(RuntimeError, match="source = skybox and skybox_dir"):
            RenderViews().upstream()


def test_far_objects_through_the_stages(tmp_path):
    """PrecomputeBoxes far_radius on two scans: derived rows in detections and objects3d, counted in
    quality.json; Score's landmark truth stays REVERIE's own boxes."""
    import luigi

    import tasks  # noqa: F401
    from tasks.perception import LiftBoxes, PrecomputeBoxes

    cfg = _small_r2r_config(tmp_path, "far_radius = 3.0\n")
    with luigi_config(cfg):
        assert luigi.build([PrecomputeBoxes(), LiftBoxes()], local_scheduler=True, workers=1, log_level="WARNING")
        root = tmp_path / "artifacts" / "r2r"
        det = pd.read_parquet(root / "boxes" / "detections.parquet")
        obj = pd.read_parquet(root / "lift" / "objects3d.parquet")
        q = json.loads((root / "boxes" / "quality.json").read_text())
        assert q["far_radius"] == 3.0 and q["counts"]["derived_detections"] == det["derived"].sum() > 0
        assert (det.loc[det.derived, "source"] == reverie.DERIVED_SOURCE).all()
        assert obj["derived"].tolist() == det["derived"].tolist() and obj["valid"].all()
        # per view the derived boxes come after REVERIE's own
        first_derived = det[det.derived].groupby(["scan", "viewpoint", "view"]).det.min()
        last_own = det[~det.derived].groupby(["scan", "viewpoint", "view"]).det.max()
        both = first_derived.index.intersection(last_own.index)
        assert len(both) and (first_derived[both] > last_own[both]).all()
        with h5py.File(root / "boxes" / "roi_features.h5") as f:
            for (s, v), n in det.groupby(["scan", "viewpoint"]).size().items():
                assert f[f"{s}_{v}"].shape[0] == n
