"""Room inference from REVERIE objects (pipeline/knowledge/rooms.py, InferRooms). Reads ../shared/data."""
from __future__ import annotations

import functools
import json
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from pipeline_env import luigi_config

from pipeline.dataset import connectivity
from pipeline.errors import InputError
from pipeline.knowledge import rooms
from pipeline.perception import reverie

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
BBOX = DATA / "REVERIE" / "BBox"
MAPPING = DATA / "matterport" / "category_mapping.tsv"
SPLITS = ("train", "val_seen", "val_unseen")

pytestmark = pytest.mark.skipif(not (BBOX.is_dir() and (DATA / "rooms").is_dir()),
                                reason="../shared/data/REVERIE or rooms/ not present")


def _labelled_scans(part: str) -> list[str]:
    lines = (DATA / "rooms" / f"{part}_room_pano_image.txt").read_text().split()
    return sorted({ln.split("/")[-2] for ln in lines})


@functools.lru_cache(maxsize=1)
def _all_paths() -> pd.DataFrame:
    return pd.DataFrame([{"split": sp, "path_id": r["path_id"], "scan": r["scan"], "path": r["path"]}
                         for sp in SPLITS for r in json.loads((DATA / "R2R" / f"R2R_{sp}.json").read_text())])


def _r2r(scans) -> pd.DataFrame:
    p = _all_paths()
    return p[p["scan"].isin(set(scans))].reset_index(drop=True)


def _train_houses(n: int) -> list[str]:
    """The first ``n`` labelled houses that R2R train paths use."""
    used = set(_all_paths().query("split == 'train'")["scan"])
    return [s for s in _labelled_scans("train") if s in used][:n]


def _tables(scans):
    vps, edges = connectivity.read_connectivity(DATA / "connectivity", scans)
    vps = connectivity.attach_rooms(vps, connectivity.read_room_labels(DATA / "rooms"))
    mapping = reverie.read_category_mapping(MAPPING)
    names = os.listdir(BBOX)
    dets = []
    for s in scans:
        boxes, _ = reverie.read_scan_boxes(BBOX, s, vps[vps.scan == s], names)
        dets.append(reverie.to_detections(boxes, mapping)[0])
    return vps, edges, pd.concat(dets, ignore_index=True), _r2r(set(scans))


@pytest.fixture(scope="module")
def houses():
    """10 train houses (their val_seen paths included) and 4 R2R test houses (labelled, no paths)."""
    return _tables(_train_houses(10) + _labelled_scans("test")[:4])


def test_splits_of_the_labels():
    vps = pd.DataFrame({"scan": ["a", "a", "a", "b", "c", "c"], "viewpoint": ["1", "2", "3", "1", "1", "2"],
                        "room": ["kitchen", "hallway", None, "bedroom", "office", None]})
    paths = pd.DataFrame({"split": ["train", "val_seen", "val_unseen"], "scan": ["a", "a", "b"],
                          "path": [["1", "3"], ["2"], ["1"]]})
    # a/2 is on a val_seen path (held out), b is a val_unseen house, c no split uses (test)
    assert list(rooms.label_splits(vps, paths)) == ["train", "val_seen", "", "val_unseen", "test", ""]


def test_inference_beats_the_majority_baseline_on_held_out_houses(houses):
    vps, edges, det, paths = houses
    table, q = rooms.infer_rooms(vps, edges, det, paths, rooms.RoomConfig(folds=3, iters=150))
    s = q["splits"]
    assert s["test"]["labelled"] > 200 and s["val_seen"]["labelled"] > 100
    # held-out houses (test) and held-out viewpoints (val_seen): well above the training-majority class
    assert s["test"]["accuracy"] > s["test"]["baseline_accuracy"] + 0.15
    assert s["val_seen"]["published_accuracy"] > s["val_seen"]["baseline_accuracy"] + 0.15
    # cross-fitting: train houses get rooms from models that never saw them, so their published rooms
    # are much worse than the in-sample fit and no better than an unseen house's
    assert s["train"]["published_accuracy"] < s["train"]["accuracy"] - 0.05
    # one row per included viewpoint, every one with a room from the trained classes
    inc = vps[vps.included]
    assert len(table) == len(inc) and list(table.columns) == rooms.TABLE_COLUMNS
    assert table["room"].isin(q["rooms"]).all() and (table["source"] == "inferred").all()
    assert ((table["probability"] > 0) & (table["probability"] <= 1)).all()
    assert q["coverage"]["all"]["viewpoints"] == len(inc)
    assert q["coverage"]["houses_without_paths"]["labelled"] == s["test"]["labelled"]
    labelled = table[table["label"].notna()]
    assert (labelled["split"] != "").all() and len(labelled) == sum(v["labelled"] for v in s.values())


def test_cross_fitted_rooms_ignore_the_labels_of_their_own_house(houses):
    vps, edges, det, paths = houses
    cfg = rooms.RoomConfig(folds=3, iters=100)
    p = rooms.prepare(vps, edges, det, paths, cfg)
    full, cross = rooms.fit_predict(p, cfg)
    house = sorted(set(p.scans[p.split == "train"]))[0]
    # relabel that house at random: its cross-fitted rooms cannot change, the full model's do
    vps2 = vps.copy()
    m = (vps2.scan == house) & vps2.room.notna() & (vps2.room.astype(str) != "nan")
    vps2.loc[m, "room"] = np.random.default_rng(0).permutation(p.rooms * 100)[: int(m.sum())]
    p2 = rooms.prepare(vps2, edges, det, paths, cfg)
    full2, cross2 = rooms.fit_predict(p2, cfg)
    own = p.scans == house
    assert p2.rooms == p.rooms
    np.testing.assert_array_equal(rooms.fit_predict(p, cfg)[0], full)  # deterministic
    np.testing.assert_array_equal(cross[own], cross2[own])
    assert not np.allclose(full[own], full2[own])
    # viewpoints of houses without training labels have no cross-fitted rooms
    assert np.isnan(cross[p.split == "test"]).all()


def test_labels_where_published(houses):
    vps, edges, det, paths = houses
    t, _ = rooms.infer_rooms(vps, edges, det, paths, rooms.RoomConfig(hops=0, graph=False, folds=2, iters=30),
                             use_labels=True)
    has = t["label"].notna()
    assert (t.loc[has, "room"] == t.loc[has, "label"]).all() and (t.loc[has, "source"] == "label").all()
    assert (t.loc[~has, "source"] == "inferred").all() and (t.loc[has, "probability"] == 1).all()


def test_naive_bayes_and_selection_on_val_seen(houses):
    vps, edges, det, paths = houses
    base = rooms.RoomConfig(folds=3, iters=60)
    cands = [replace(base, hops=0, graph=False), replace(base, model="naive_bayes", hops=1, graph=False)]
    best, tried = rooms.select(vps, edges, det, paths, cands, l2s=(1e-2, 1.0))
    # both candidates, then the logistic regression's features at each other l2
    assert len(tried) == 2 + 2 and [r["l2"] for r in tried if r["model"] == "logreg"] == [base.l2, 1e-2, 1.0]
    top = max(tried, key=lambda r: r["val_seen_cross_fitted"])  # the first of equal ones, as select
    assert best == rooms.RoomConfig(**{k: top[k] for k in rooms.RoomConfig.__dataclass_fields__})
    assert all(0 <= r["val_seen_cross_fitted"] <= 1 for r in tried)


def test_bad_input():
    vps = pd.DataFrame({"scan": ["a"], "viewpoint": ["1"], "room": [None]})
    paths = pd.DataFrame({"split": ["train"], "scan": ["a"], "path": [["1"]]})
    det = pd.DataFrame({"scan": ["a"], "viewpoint": ["1"], "view": [0], "mpcat40": ["chair"], "area": [1.0]})
    edges = pd.DataFrame({"scan": [], "src": [], "dst": []})
    assert not rooms.has_training_labels(vps, paths)
    with pytest.raises(InputError, match="room labels"):
        rooms.prepare(vps, edges, det, paths, rooms.RoomConfig())
    vps["room"] = ["kitchen"]
    with pytest.raises(InputError, match="mpcat40"):
        rooms.prepare(vps, edges, det.drop(columns="mpcat40"), paths, rooms.RoomConfig())
    with pytest.raises(ValueError, match="hops"):
        rooms.RoomConfig(hops=3)


# ----------------------------------------------------------------------------- the stage

def _small_r2r(tmp: Path, scans: list[str]) -> Path:
    """A data tree of a few scans: graphs (links), R2R paths and room labels (filtered copies)."""
    data = tmp / "data"
    for sub in ("connectivity", "R2R", "rooms"):
        (data / sub).mkdir(parents=True)
    for s in scans:
        os.symlink(DATA / "connectivity" / f"{s}_connectivity.json", data / "connectivity" / f"{s}_connectivity.json")
    (data / "connectivity" / "scans.txt").write_text("\n".join(scans) + "\n")
    for sp in SPLITS:
        recs = [r for r in json.loads((DATA / "R2R" / f"R2R_{sp}.json").read_text()) if r["scan"] in scans]
        (data / "R2R" / f"R2R_{sp}.json").write_text(json.dumps(recs))
    for part in ("train", "test"):
        img = (DATA / "rooms" / f"{part}_room_pano_image.txt").read_text().splitlines()
        lab = (DATA / "rooms" / f"{part}_room_pano_label.txt").read_text().splitlines()
        keep = [k for k, ln in enumerate(img) if ln.split("/")[-2] in scans]
        (data / "rooms" / f"{part}_room_pano_image.txt").write_text("".join(img[k] + "\n" for k in keep))
        (data / "rooms" / f"{part}_room_pano_label.txt").write_text("".join(lab[k] + "\n" for k in keep))
    return data


@pytest.mark.slow
def test_infer_rooms_stage_feeds_the_room_triples(tmp_path):
    """luigi.build of InferRooms + KnowledgeTriples on real R2R, 3 scans (2 train houses, 1 test house)."""
    import luigi

    import tasks  # noqa: F401
    from tasks.knowledge import InferRooms, KnowledgeTriples

    scans = _train_houses(2) + _labelled_scans("test")[:1]
    data = _small_r2r(tmp_path, scans)
    cfg = tmp_path / "r2r.cfg"
    cfg.write_text(f"[dataset]\nname = r2r\ndata_dir = {data}\nroot = {tmp_path / 'artifacts'}\n"
                   f"[PrecomputeBoxes]\nbackend = reverie\nreverie_dir = {DATA / 'REVERIE'}\n"
                   f"category_mapping = {MAPPING}\n[InferRooms]\nfolds = 2\niters = 100\n")
    with luigi_config(cfg):
        assert "rooms" in KnowledgeTriples().requires()
        assert luigi.build([KnowledgeTriples()], local_scheduler=True, workers=1, log_level="WARNING")
        root = tmp_path / "artifacts" / "r2r"
        t = pd.read_parquet(root / "rooms" / "viewpoint_rooms.parquet")
        q = json.loads((root / "rooms" / "quality.json").read_text())
        vps = pd.read_parquet(root / "import" / "viewpoints.parquet")
        assert set(t["scan"]) == set(scans) and (t["source"] == "inferred").all()
        assert {"train", "val_seen", "test"} <= set(q["splits"]) and "inferred everywhere" in q["room_source"]
        assert q["splits"]["test"]["labelled"] > 0 and 0 <= q["splits"]["test"]["accuracy"] <= 1
        # the room triples take InferRooms' rooms, for the test house too (no path, no label used)
        trip = pd.read_parquet(root / "triples" / "triples.parquet")
        room = trip[trip["source"] == "room"].merge(t, on=["scan", "viewpoint"])
        assert len(room) > 0 and (room["obj"] == room["room"]).all() and scans[-1] in set(room["scan"])
        assert len(t) == int(vps["included"].sum())
        assert InferRooms().complete() and KnowledgeTriples().complete()
