"""R4R from R2R (published google-research semantics) and the per-scan graph utilities."""
from pathlib import Path

import networkx as nx
import numpy as np
import pandas as pd
import pytest

from pipeline.dataset.connectivity import edge_geometry
from pipeline.errors import InputError
from pipeline.dataset.graph import Graphs
from pipeline.dataset.r4r import ARROW_SCHEMAS, R4R_INSTR_EXTRA, R4R_PATH_EXTRA, derive_r4r, r4r_summary

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="module")
def val_seen():
    if not (DATA / "R2R" / "R2R_val_seen.json").is_file():
        pytest.skip(f"{DATA} not present")
    from pipeline.dataset.connectivity import read_connectivity
    from pipeline.dataset.r2r_json import read_r2r

    p, i = read_r2r(DATA / "R2R" / "R2R_val_seen.json", "val_seen")
    vp, edges = read_connectivity(DATA / "connectivity", sorted(p["scan"].unique()))
    return p, i, vp, edges, Graphs(edges, vp)


@pytest.fixture(scope="module")
def r4r_val_seen(val_seen):
    p, i, _, _, g = val_seen
    return derive_r4r(p, i, g, "val_seen")


def test_val_seen_matches_published_counts(r4r_val_seen):
    P, I = r4r_val_seen
    # google-research/r4r README, R2R_val_seen.json: 115 paths, 1035 instructions,
    # average path length 12.2173913043 steps, shortest path 7.0 steps, 20.36 m / 11.11 m.
    s = r4r_summary(P, I)
    assert s["total_paths"] == 115 and s["total_instructions"] == 1035
    assert s["avg_path_length_steps"] == pytest.approx(12.2173913043)
    assert s["avg_shortest_path_length_steps"] == pytest.approx(7.0)
    assert s["avg_path_distance_m"] == pytest.approx(20.3605171182, abs=0.02)
    assert s["avg_shortest_path_distance_m"] == pytest.approx(11.1137253455, abs=0.02)
    assert list(P.columns) == ["split", "path_id", "scan", "path", "heading", "distance"] + R4R_PATH_EXTRA
    assert list(I.columns) == ["split", "instr_id", "path_id", "text", "sub_instructions", "chunk_view"] + R4R_INSTR_EXTRA
    assert P["path_id"].tolist() == list(range(115))


def test_val_seen_paths_are_valid_joins(val_seen, r4r_val_seen):
    p, i, _, edges, g = val_seen
    P, I = r4r_val_seen
    src = p.set_index("path_id")
    ekeys = set(zip(edges["scan"], edges["src"], edges["dst"]))
    texts = i.set_index("instr_id")["text"]
    for r in P.itertuples(index=False):
        assert all((r.scan, a, b) in ekeys for a, b in zip(r.path[:-1], r.path[1:]))
        A, B = list(src.at[r.first_path_id, "path"]), list(src.at[r.second_path_id, "path"])
        assert r.first_path_id != r.second_path_id and src.at[r.second_path_id, "scan"] == r.scan
        assert list(r.path) == A[:-1] + list(r.connect_path) + B[1:]
        assert r.connect_path[0] == A[-1] and r.connect_path[-1] == B[0]
        assert r.connect_distance <= 3.0
        assert r.distance == pytest.approx(g.path_length(r.scan, r.path))
        assert r.heading == src.at[r.first_path_id, "heading"]
    for r in I.itertuples(index=False):
        assert r.text == texts[r.first_instr_id].strip() + " " + texts[r.second_instr_id].strip()
    # Every pairing of A's and B's instructions, numbered {path_id}_{k}.
    per = I.groupby("path_id").size()
    for r in P.itertuples(index=False):
        na = (i["path_id"] == r.first_path_id).sum()
        nb = (i["path_id"] == r.second_path_id).sum()
        assert per[r.path_id] == na * nb
    assert I["instr_id"].tolist() == [f"{pid}_{k}" for pid, n in per.items() for k in range(n)]


def test_val_seen_pairs_match_networkx_reference(val_seen, r4r_val_seen):
    """Independent reference: networkx Dijkstra on the 3-D edge lengths, brute-force pairs."""
    p, _, _, edges, _ = val_seen
    P, _ = r4r_val_seen
    want = []
    for scan, grp in p.groupby("scan", sort=False):
        e = edges[edges["scan"] == scan]
        G = nx.Graph()
        G.add_weighted_edges_from(zip(e["src"], e["dst"], e["distance"]))
        for a in grp.itertuples():
            near = nx.single_source_dijkstra_path_length(G, a.path[-1], cutoff=3.0)
            for b in grp.itertuples():
                if a.path_id != b.path_id and near.get(b.path[0], np.inf) <= 3.0:
                    want.append((a.path_id, b.path_id))
    assert list(zip(P["first_path_id"], P["second_path_id"])) == want


# ------------------------------------------------------------------------ toy semantics

def toy_edges(coords, links, scan="t"):
    pairs = list(links) + [(b, a) for a, b in links]
    pos = {k: np.array([*v, 0.0]) for k, v in coords.items()}
    d, h, el = edge_geometry(np.array([pos[a] for a, _ in pairs]), np.array([pos[b] for _, b in pairs]))
    return pd.DataFrame({"scan": scan, "src": [a for a, _ in pairs], "dst": [b for _, b in pairs],
                         "distance": d, "heading": h, "elevation": el})


def toy_tables(specs, split="s"):
    P = pd.DataFrame([{"split": split, "path_id": pid, "scan": "t", "path": list(nodes), "heading": 0.1 * pid,
                       "distance": 0.0} for pid, nodes, _ in specs])
    I = pd.DataFrame([{"split": split, "instr_id": f"{pid}_{k}", "path_id": pid, "text": t,
                       "sub_instructions": [t], "chunk_view": [[1, len(nodes)]]}
                      for pid, nodes, texts in specs for k, t in enumerate(texts)])
    return P, I


# a line a-b-c-d-e with 3 m hops, plus f 3.01 m beyond e.
LINE = {"a": (0, 0), "b": (0, 3), "c": (0, 6), "d": (0, 9), "e": (0, 12), "f": (0, 15.01)}
LINE_LINKS = [("a", "b"), ("b", "c"), ("c", "d"), ("d", "e"), ("e", "f")]


def test_join_when_end_equals_start_and_threshold_inclusive():
    g = Graphs(toy_edges(LINE, LINE_LINKS))
    P, I = toy_tables([(1, "abc", ["go up. ", "climb"]), (2, "cde", [" walk on"]), (3, "def", ["x"]),
                       (4, "ef", ["y"])])
    rp, ri = derive_r4r(P, I, g, "s")
    pairs = list(zip(rp["first_path_id"], rp["second_path_id"]))
    # 1 ends at c = start of 2 (0 m); 1 -> 3 is exactly 3.0 m (kept); 1 -> 4 is 6 m (not);
    # 2 -> 4 is 0 m; 3 ends at f, 3.01 m from e (not joined to 4).
    assert pairs == [(1, 2), (1, 3), (2, 3), (2, 4)]
    j12 = rp.iloc[0]
    assert j12["path"] == list("abcde") and j12["connect_path"] == ["c"] and j12["connect_distance"] == 0.0
    assert rp.iloc[1]["path"] == list("abcdef") and rp.iloc[1]["connect_path"] == ["c", "d"]
    assert rp.iloc[1]["connect_distance"] == pytest.approx(3.0)
    assert j12["distance"] == pytest.approx(12.0) and j12["heading"] == pytest.approx(0.1)
    assert j12["shortest_path"] == list("abcde") and j12["shortest_path_distance"] == pytest.approx(12.0)
    # Instructions: A-major pairing, stripped and joined by one space; spans shifted onto the join.
    i12 = ri[ri["path_id"] == 0]
    assert i12["text"].tolist() == ["go up. walk on", "climb walk on"]
    assert i12["instr_id"].tolist() == ["0_0", "0_1"]
    assert i12["chunk_view"].iloc[0] == [[1, 3], [3, 5]]
    assert ri[ri["path_id"] == 1]["chunk_view"].iloc[0] == [[1, 3], [4, 6]]


def test_parquet_inputs_and_outputs(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq
    from pipeline.dataset.importer import ARROW_SCHEMAS as CANON

    g = Graphs(toy_edges(LINE, LINE_LINKS))
    P, I = toy_tables([(1, "abc", ["go up", "climb"]), (2, "cde", ["walk on"])])
    for df, name in ((P, "paths"), (I, "instructions")):
        pq.write_table(pa.Table.from_pandas(df, schema=CANON[name], preserve_index=False), tmp_path / f"{name}.pq")
    P2, I2 = pd.read_parquet(tmp_path / "paths.pq"), pd.read_parquet(tmp_path / "instructions.pq")
    rp, ri = derive_r4r(P2, I2, g, "s")
    assert rp["path"].tolist() == [list("abcde")] and ri["chunk_view"].tolist() == [[[1, 3], [3, 5]]] * 2
    for df, name in ((rp, "paths"), (ri, "instructions")):
        t = pa.Table.from_pandas(df, schema=ARROW_SCHEMAS[name], preserve_index=False)
        assert t.column_names == list(df.columns)
    assert t.column("second_instr_id").to_pylist() == ["2_0", "2_0"]


def test_self_join_only_when_asked():
    # A 2-node path a-b (3 m) returns to its start within 3 m.
    g = Graphs(toy_edges(LINE, LINE_LINKS))
    P, I = toy_tables([(1, "ab", ["go"])])
    assert len(derive_r4r(P, I, g, "s")[0]) == 0
    rp, ri = derive_r4r(P, I, g, "s", allow_self=True)
    assert rp["path"].tolist() == [list("abab")] and ri["text"].tolist() == ["go go"]


def test_bad_input():
    g = Graphs(toy_edges(LINE, LINE_LINKS))
    P, I = toy_tables([(1, "abc", ["go"]), (2, "cz", ["x"])])
    with pytest.raises(InputError) as e:
        derive_r4r(P, I, g, "s")
    assert "z" in str(e.value)
    with pytest.raises(InputError):
        derive_r4r(P, I, g, "nope")
    with pytest.raises(InputError) as e:
        g.path_length("t", list("ac"), record=7)
    assert e.value.record == 7 and "a -> c" in str(e.value)


# ----------------------------------------------------------------------------- graph

def test_graph_all_pairs_match_networkx(val_seen):
    _, _, _, edges, g = val_seen
    for scan in sorted(edges["scan"].unique())[:3]:
        e = edges[edges["scan"] == scan]
        G = nx.Graph()
        G.add_weighted_edges_from(zip(e["src"], e["dst"], e["distance"]))
        ref = dict(nx.all_pairs_dijkstra_path_length(G))
        nodes, D = g.distances(scan)
        want = np.array([[ref[a].get(b, np.inf) for b in nodes] for a in nodes])
        np.testing.assert_allclose(D, want, rtol=0, atol=1e-9)
        a, b = nodes[0], nodes[-1]
        sp = g.shortest_path(scan, a, b)
        if np.isfinite(D[0, -1]):
            assert sp[0] == a and sp[-1] == b
            assert g.path_length(scan, sp) == pytest.approx(D[0, -1])
        assert g.shortest_path(scan, a, a) == [a]


@pytest.mark.slow
@pytest.mark.parametrize("split, paths, instructions", [("val_unseen", 5018, 45162), ("train", 25930, 233613)])
def test_other_splits_close_to_published(split, paths, instructions):
    """val_seen matches the README exactly; on these two splits the copies of R2R and the
    connectivity graphs here give a few pairs more/less (train: 14039 instructions here vs
    14025 in the R2R release), so the published counts are checked to 0.2%."""
    if not (DATA / "R2R" / f"R2R_{split}.json").is_file():
        pytest.skip(f"{DATA} not present")
    from pipeline.dataset.connectivity import read_connectivity
    from pipeline.dataset.r2r_json import read_r2r

    p, i = read_r2r(DATA / "R2R" / f"R2R_{split}.json", split)
    _, edges = read_connectivity(DATA / "connectivity", sorted(p["scan"].unique()))
    P, I = derive_r4r(p, i, edges, split)
    assert abs(len(P) - paths) / paths < 0.002
    assert abs(len(I) - instructions) / instructions < 0.002
    assert I.groupby("path_id").size().sum() == len(I)


def test_sample_paths_is_seeded_ordered_and_keeps_all_instructions(r4r_val_seen):
    from pipeline.dataset.r4r import sample_paths

    P, I = r4r_val_seen
    p1, i1 = sample_paths(P, I, 40, seed=3)
    p2, i2 = sample_paths(P, I, 40, seed=3)
    assert len(p1) == 40 and p1.equals(p2) and i1.equals(i2)
    assert p1["path_id"].is_monotonic_increasing  # original order kept
    assert set(i1["path_id"]) == set(p1["path_id"])
    assert len(i1) == int(I["path_id"].isin(set(p1["path_id"])).sum())  # every instruction of a kept path
    assert not sample_paths(P, I, 40, seed=4)[0]["path_id"].equals(p1["path_id"])
    full_p, full_i = sample_paths(P, I, 0)
    assert full_p is P and full_i is I
    with pytest.raises(ValueError, match="max_paths"):
        sample_paths(P, I, -1)
