"""Speaker augmentation: path sampling constraints and R2R JSON export round trip."""
import json
import shutil
from pathlib import Path

import networkx as nx
import numpy as np
import pandas as pd
import pytest

from pipeline.dataset.augment import augmentation_stats, export_r2r_json, sample_augmentation_paths
from pipeline.dataset.importer import import_dataset, read_r2r
from pipeline.errors import InputError

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SCAN = "17DRP5sb8fy"


def grid(scan, n, rng):
    """n x n grid house with jittered positions (unique shortest paths), 4-neighbour edges."""
    ij = [(i, j) for i in range(n) for j in range(n)]
    xy = {f"{scan}_{i}_{j}": (2.0 * i + rng.uniform(-0.3, 0.3), 2.0 * j + rng.uniform(-0.3, 0.3)) for i, j in ij}
    vp = pd.DataFrame({"scan": scan, "viewpoint": list(xy), "x": [p[0] for p in xy.values()],
                       "y": [p[1] for p in xy.values()], "z": 0.0, "included": True})
    rows = []
    for i, j in ij:
        for di, dj in ((1, 0), (0, 1)):
            if i + di < n and j + dj < n:
                a, b = f"{scan}_{i}_{j}", f"{scan}_{i + di}_{j + dj}"
                d = float(np.hypot(*(np.subtract(xy[a], xy[b]))))
                rows += [(scan, a, b, d), (scan, b, a, d)]
    return vp, pd.DataFrame(rows, columns=["scan", "src", "dst", "distance"])


@pytest.fixture(scope="module")
def houses():
    rng = np.random.default_rng(3)
    parts = [grid("trainA", 6, rng), grid("trainB", 5, rng), grid("heldout", 6, rng)]
    vp = pd.concat([p[0] for p in parts], ignore_index=True)
    edges = pd.concat([p[1] for p in parts], ignore_index=True)
    graphs = {s: nx.from_pandas_edgelist(edges[edges.scan == s], "src", "dst", "distance")
              for s in ("trainA", "trainB", "heldout")}
    train = pd.DataFrame({"split": "train", "path_id": [10, 11, 12], "scan": ["trainA", "trainA", "trainB"],
                          "heading": 0.0, "distance": 0.0,
                          "path": [nx.shortest_path(graphs["trainA"], "trainA_0_0", "trainA_3_2", "distance"),
                                   nx.shortest_path(graphs["trainA"], "trainA_5_5", "trainA_1_5", "distance"),
                                   nx.shortest_path(graphs["trainB"], "trainB_0_4", "trainB_4_4", "distance")]})
    return vp, edges, graphs, train


def test_constraints(houses):
    vp, edges, graphs, train = houses
    out = sample_augmentation_paths(vp, edges, train, 300, seed=0)
    assert list(out.columns) == ["split", "path_id", "scan", "path", "heading", "distance"]
    assert len(out) == 300 and (out["split"] == "aug").all()
    steps = out["path"].map(len) - 1
    assert steps.between(4, 7).all() and steps.nunique() > 1
    assert set(out["scan"]) == {"trainA", "trainB"}  # training houses only
    known_ends = {(s, p[0], p[-1]) for s, p in zip(train.scan, train.path)}
    known_seq = {tuple(p) for p in train.path}
    assert not ({(s, p[0], p[-1]) for s, p in zip(out.scan, out.path)} & known_ends)
    assert not ({tuple(p) for p in out.path} & known_seq)
    assert not out["path"].map(tuple).duplicated().any()
    for s, p, d in zip(out.scan, out.path, out.distance):
        g = graphs[s]
        assert all(g.has_edge(a, b) for a, b in zip(p[:-1], p[1:]))  # consecutive viewpoints are edges
        assert len(set(p)) == len(p)
        assert d == pytest.approx(sum(g[a][b]["distance"] for a, b in zip(p[:-1], p[1:])))
        assert d == pytest.approx(nx.shortest_path_length(g, p[0], p[-1], "distance"))  # a shortest path
    assert ((out.heading >= 0) & (out.heading < 2 * np.pi)).all() and out.heading.std() > 1.0
    assert out["path_id"].min() == 13 and out["path_id"].is_unique


def test_deterministic_and_seeded(houses):
    vp, edges, _, train = houses
    a = sample_augmentation_paths(vp, edges, train, 50, seed=7)
    b = sample_augmentation_paths(vp.sample(frac=1, random_state=1), edges.sample(frac=1, random_state=2),
                                  train, 50, seed=7)
    pd.testing.assert_frame_equal(a, b)  # row order of the inputs does not matter
    c = sample_augmentation_paths(vp, edges, train, 50, seed=8)
    assert not a["path"].map(tuple).equals(c["path"].map(tuple))


def test_all_candidates_and_limits(houses):
    vp, edges, graphs, train = houses
    every = sample_augmentation_paths(vp, edges, train, None, seed=0)
    # count candidates independently with networkx
    want = 0
    for s in ("trainA", "trainB"):
        lens = dict(nx.all_pairs_dijkstra_path(graphs[s], weight="distance"))
        ends = {(p[0], p[-1]) for sc, p in zip(train.scan, train.path) if sc == s}
        want += sum(4 <= len(p) - 1 <= 7 and (a, b) not in ends for a, d in lens.items() for b, p in d.items())
    assert len(every) == want
    with pytest.raises(ValueError, match=f"only {want} candidate"):
        sample_augmentation_paths(vp, edges, train, want + 1, seed=0)
    short = sample_augmentation_paths(vp, edges, train, None, seed=0, min_steps=2, max_steps=2, min_distance=4.2)
    assert (short["path"].map(len) == 3).all() and (short["distance"] >= 4.2).all()
    val = pd.DataFrame({"path_id": [500], "scan": ["trainA"], "path": [every["path"].iloc[0]]})
    ex = sample_augmentation_paths(vp, edges, train, None, seed=0, exclude_paths=val)
    assert len(ex) == want - 1 and ex["path_id"].min() == 501
    with pytest.raises(ValueError, match="already exist"):
        sample_augmentation_paths(vp, edges, train, 5, seed=0, start_id=9)
    with pytest.raises(InputError, match="'path'"):
        sample_augmentation_paths(vp, edges, train.drop(columns=["path"]), 5, seed=0)
    s = augmentation_stats(every)
    assert s["paths"] == want and s["min_steps"] >= 4 and s["max_steps"] <= 7


@pytest.fixture(scope="module")
def real_scan():
    if not (DATA / "R2R" / "R2R_train.json").is_file():
        pytest.skip(f"{DATA} not present")
    from pipeline.dataset.connectivity import read_connectivity

    paths, _ = read_r2r(DATA / "R2R" / "R2R_train.json", "train")
    vp, edges = read_connectivity(DATA / "connectivity", [SCAN])
    return vp, edges, paths[paths.scan == SCAN].reset_index(drop=True), paths


def test_real_house_and_round_trip(real_scan, tmp_path):
    vp, edges, train, all_train = real_scan
    out = sample_augmentation_paths(vp, edges, train, 40, seed=1, reserved_ids=all_train["path_id"])
    assert out["path_id"].min() > all_train["path_id"].max()
    g = nx.from_pandas_edgelist(edges, "src", "dst", "distance")
    for p, d in zip(out.path, out.distance):
        assert 4 <= len(p) - 1 <= 7
        assert d == pytest.approx(nx.shortest_path_length(g, p[0], p[-1], "distance"))
    gens = {int(pid): [f"walk ahead {k} and stop.", f"turn left near path {pid}."] for k, pid in enumerate(out.path_id)}

    root = tmp_path / "aug_data"
    (root / "connectivity").mkdir(parents=True)
    shutil.copy(DATA / "connectivity" / f"{SCAN}_connectivity.json", root / "connectivity")
    (root / "connectivity" / "scans.txt").write_text(SCAN + "\n")
    f = export_r2r_json(out, gens, root / "R2R" / "R2R_aug.json")
    recs = json.loads(f.read_text())
    assert set(recs[0]) == {"distance", "scan", "path_id", "path", "heading", "instructions"}

    p2, i2 = read_r2r(f, "aug")
    pd.testing.assert_frame_equal(p2, out.reset_index(drop=True), check_like=True)
    got = import_dataset(root, ["aug"], rooms=False)  # checks every hop is an edge of the graph
    pd.testing.assert_frame_equal(got["paths"], out.reset_index(drop=True), check_like=True)
    ins = got["instructions"]
    assert len(ins) == 2 * len(out)
    assert ins.set_index("instr_id").loc[f"{out.path_id[3]}_1", "text"] == f"turn left near path {out.path_id[3]}."


def test_export_errors(houses, tmp_path):
    vp, edges, _, train = houses
    out = sample_augmentation_paths(vp, edges, train, 3, seed=0)
    gens = {int(out.path_id[0]): "go", int(out.path_id[1]): ["stop"]}
    with pytest.raises(InputError, match=f"record {out.path_id[2]}: field 'path_id'"):
        export_r2r_json(out, gens, tmp_path / "a.json")
    assert not (tmp_path / "a.json").exists()
    f = export_r2r_json(out, gens, tmp_path / "a.json", drop_missing=True)
    assert [r["instructions"] for r in json.loads(f.read_text())] == [["go"], ["stop"]]
    with pytest.raises(InputError, match="_0: field 'text'"):
        export_r2r_json(out, {int(p): ["  "] for p in out.path_id}, tmp_path / "b.json")
    table = pd.DataFrame({"model": "sas", "split": "aug", "path_id": np.repeat(out.path_id.to_numpy(), 2),
                          "text": ["a b", "c d"] * 3})
    f = export_r2r_json(out, table, tmp_path / "c.json")
    assert all(r["instructions"] == ["a b", "c d"] for r in json.loads(f.read_text()))
