"""Path mixing: each constraint on tiny hand-built houses, determinism, bounds, bad input,
and every generated pair of real FGR2R val_seen sources checked against the rules."""
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.language import path_mixing
from pipeline.dataset.connectivity import edge_geometry
from pipeline.errors import InputError
from pipeline.language.path_mixing import (ARROW_SCHEMAS, build_micro_instructions, mix_paths, mix_stats, spacy_pos_filter,
                                  stats_table, write_r2r_json)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def keep_all(texts):
    return np.ones(len(texts), bool)


# --------------------------------------------------------------------------- toy houses

def house(coords: dict, links, scan="toy"):
    """viewpoints/edges tables of one scan from {name: (x, y)} and undirected links."""
    vp = pd.DataFrame({"scan": scan, "viewpoint": list(coords),
                       "x": [c[0] for c in coords.values()], "y": [c[1] for c in coords.values()],
                       "z": 0.0, "height": 1.5, "included": True, "room": None})
    pairs = [(a, b) for a, b in links] + [(b, a) for a, b in links]
    pos = {k: np.array([v[0], v[1], 0.0]) for k, v in coords.items()}
    src = np.array([pos[a] for a, _ in pairs])
    dst = np.array([pos[b] for _, b in pairs])
    d, h, e = edge_geometry(src, dst)
    edges = pd.DataFrame({"scan": scan, "src": [a for a, _ in pairs], "dst": [b for _, b in pairs],
                          "distance": d, "heading": h, "elevation": e})
    return vp, edges


def sources(specs, scan="toy", split="train"):
    """paths/instructions from [(path_id, nodes, [(spans, texts), ...])]."""
    P, I = [], []
    for pid, nodes, instrs in specs:
        P.append({"split": split, "path_id": pid, "scan": scan, "path": list(nodes), "heading": 0.5,
                  "distance": 0.0})
        for k, (spans, texts) in enumerate(instrs):
            I.append({"split": split, "instr_id": f"{pid}_{k}", "path_id": pid, "text": " ".join(texts),
                      "sub_instructions": list(texts), "chunk_view": [list(s) for s in spans] if spans else None})
    return pd.DataFrame(P), pd.DataFrame(I)


def mix(specs, coords, links, n=50, seed=0, **kw):
    vp, edges = house(coords, links)
    p, i = sources(specs)
    kw.setdefault("batch_walks", 1024)
    kw.setdefault("pos_filter", keep_all)
    return mix_paths(p, i, vp, edges, n, seed, **kw)


def trajectories(paths_df):
    return {tuple(p) for p in paths_df["path"]}


# ------------------------------------------------------------------------ rule checker

def check_pairs(paths_df, instr_df, src_paths, vp, edges, min_length=5.0, max_length=20.0,
                max_step=3.0, max_turn_deg=150.0):
    """Assert every generated pair obeys the rules; returns the number checked."""
    ekey = {(s, a, b): (d, h) for s, a, b, d, h in
            edges[["scan", "src", "dst", "distance", "heading"]].itertuples(index=False)}
    src_by_id = {pid: list(p) for pid, p in zip(src_paths["path_id"], src_paths["path"])}
    src_set = {(s, tuple(p)) for s, p in zip(src_paths["scan"], src_paths["path"])}
    assert list(paths_df["path_id"]) == list(instr_df["path_id"])
    for p, ins in zip(paths_df.itertuples(index=False), instr_df.itertuples(index=False)):
        nodes, scan = list(p.path), p.scan
        assert len(set(nodes)) == len(nodes), f"revisit in {nodes}"              # (2) no loops
        hops = [ekey.get((scan, a, b)) for a, b in zip(nodes[:-1], nodes[1:])]
        assert all(h is not None for h in hops), "hop without an edge"
        d = np.array([h[0] for h in hops])
        assert np.all(d[1:-1] <= max_step + 1e-9), f"edge > {max_step} m inside {nodes}"  # (1)
        assert (scan, nodes[0], nodes[-1]) not in ekey                            # (3)
        assert min_length - 1e-9 <= p.distance <= max_length + 1e-9               # bounds
        assert p.distance == pytest.approx(d.sum())
        assert (scan, tuple(nodes)) not in src_set                                 # new trajectory
        cv = ins.chunk_view
        assert cv[0][0] == 1 and cv[-1][1] == len(nodes)
        assert all(b[0] == a[1] for a, b in zip(cv[:-1], cv[1:]))
        assert len(ins.sub_instructions) == len(cv) == len(p.source_path_ids) == len(ins.source_instr_ids)
        assert ins.text == path_mixing.join_micro(list(ins.sub_instructions))  # default "r2r"
        for j, (span, spid, sspans) in enumerate(zip(cv, p.source_path_ids, ins.source_spans)):
            if j > 0:  # junction turn between units
                h_in, h_out = hops[span[0] - 2][1], hops[span[0] - 1][1]
                turn = abs((h_out - h_in + np.pi) % (2 * np.pi) - np.pi)
                assert np.rad2deg(turn) <= max_turn_deg + 1e-6
            # The micro-instruction describes exactly these viewpoints of its source path.
            s, e = sspans[0][0], sspans[-1][1]
            sp = src_by_id[spid]
            assert sp[s - 1:e] == nodes[span[0] - 1:span[1]]
            if j == 0:
                assert s == 1                       # starts like a source path
            if j == len(cv) - 1:
                assert e == len(sp)                 # ends like a source path
    return len(paths_df)


# ------------------------------------------------------------------ constraint (1)

STEP_COORDS = {"a": (0, -4), "b": (0, 0), "c": (0, 4), "d": (0, 6), "e": (0, 10), "f": (-3, 0), "g": (4, 0)}
STEP_LINKS = [("a", "b"), ("b", "c"), ("c", "d"), ("d", "e"), ("f", "b"), ("b", "g")]
STEP_SPECS = [(1, "abcde", [([[1, 2], [2, 4], [4, 5]], ["leave the den", "walk the hall", "stop at the bed"])]),
              (2, "fbg", [([[1, 2], [2, 3]], ["cross the rug", "stop by the lamp"])])]


def test_max_step_between_inner_nodes_and_first_last_exempt():
    p, i, st = mix(STEP_SPECS, STEP_COORDS, STEP_LINKS)
    # a-b and b-g are 4 m but are the first/last edge: allowed. f-b-c-d-e needs the 4 m
    # inner edge b-c: forbidden at 3 m, produced once the limit is 5 m.
    assert trajectories(p) == {tuple("abg")}
    p5, _, _ = mix(STEP_SPECS, STEP_COORDS, STEP_LINKS, max_step=5.0)
    assert trajectories(p5) == {tuple("abg"), tuple("fbcde")}
    assert st["exhausted"] and st["pairs"] == 1


# ------------------------------------------------------------------ constraint (2)

LOOP_COORDS = {"p": (0, 0), "q": (3, 0), "r": (3, 3), "s": (0, 3), "t": (3, 6), "w": (6, 3),
               "v": (0, -3), "v2": (0, -6)}
LOOP_LINKS = [("p", "q"), ("q", "r"), ("r", "s"), ("s", "p"), ("r", "t"), ("w", "r"), ("p", "v"), ("v", "v2")]
LOOP_SPECS = [(1, ["p", "q", "r", "t"], [([[1, 2], [2, 3], [3, 4]], ["exit the den", "pass the sofa", "stop at the bed"])]),
              (2, ["w", "r", "s", "p", "v", "v2"], [([[1, 2], [2, 4], [4, 6]], ["leave the porch", "walk the hall", "stop at the door"])])]


def test_no_revisited_node():
    p, _, _ = mix(LOOP_SPECS, LOOP_COORDS, LOOP_LINKS)
    # p-q-r + r-s-p (back to p) + p-v-v2 chains unit ends to starts and meets (1), (3) and the
    # length bounds; only the no-revisit rule excludes it.
    assert ("p", "q", "r", "s", "p", "v", "v2") not in trajectories(p)
    assert trajectories(p) == {("w", "r", "t")}


TURN_COORDS = {"a": (0, -3), "b": (0, 0), "c": (3, 0), "y0": (-3, 0), "h": (0.8, -2.8), "y3": (0.8, -5.8)}
TURN_LINKS = [("a", "b"), ("b", "c"), ("y0", "b"), ("b", "h"), ("h", "y3")]
TURN_SPECS = [(1, ["a", "b", "c"], [([[1, 2], [2, 3]], ["walk up the hall", "stop at the desk"])]),
              (2, ["y0", "b", "h", "y3"], [([[1, 2], [2, 3], [3, 4]], ["cross the room", "go round the table", "stop at the sink"])])]


def test_sharp_reversal_rejected():
    p, _, _ = mix(TURN_SPECS, TURN_COORDS, TURN_LINKS)
    # a->b heads north, b->h heads ~165 deg: a reversal at the junction.
    assert trajectories(p) == {("y0", "b", "c")}
    p170, _, _ = mix(TURN_SPECS, TURN_COORDS, TURN_LINKS, max_turn_deg=170)
    assert trajectories(p170) == {("y0", "b", "c"), ("a", "b", "h", "y3")}


# ------------------------------------------------------------------ constraint (3)

ADJ_COORDS = {"a": (0, 0), "b": (0, 3), "c": (0, 6), "d": (-3, 3), "e": (3, 3)}
ADJ_LINKS = [("a", "b"), ("b", "c"), ("d", "b"), ("b", "e")]
ADJ_SPECS = [(1, "abc", [([[1, 2], [2, 3]], ["walk to the hall", "stop at the desk"])]),
             (2, "dbe", [([[1, 2], [2, 3]], ["cross the rug", "stop at the sink"])])]


def test_start_and_end_share_no_edge():
    p, _, _ = mix(ADJ_SPECS, ADJ_COORDS, ADJ_LINKS)
    assert trajectories(p) == {tuple("abe"), tuple("dbc")}
    # The same house with a direct a-e edge: a-b-e now starts and ends on one edge.
    p2, _, _ = mix(ADJ_SPECS, ADJ_COORDS, ADJ_LINKS + [("a", "e")])
    assert trajectories(p2) == {tuple("dbc")}


# ------------------------------------------------------------------ constraint (4)

SHARE_COORDS = {"a": (0, 0), "b": (0, 3), "c": (0, 6), "d": (3, 6), "e": (-3, 3), "f": (3, 3)}
SHARE_LINKS = [("a", "b"), ("b", "c"), ("b", "d"), ("e", "b"), ("b", "f")]
SHARE_SPECS = [(1, "abc", [([[1, 2], [2, 3]], ["walk past the piano", "stop at the desk"])]),
               (2, "abd", [([[1, 2], [2, 3]], ["walk past the fridge", "stop at the sink"])]),
               (3, "ebf", [([[1, 2], [2, 3]], ["cross the rug", "stop at the bed"])])]


def test_shared_edge_text_chosen_at_random_and_seeded():
    def first_abf_text(seed):
        p, i, _ = mix(SHARE_SPECS, SHARE_COORDS, SHARE_LINKS, n=10, seed=seed)
        k = [j for j, t in enumerate(p["path"]) if t == list("abf")][0]
        return i["sub_instructions"].iloc[k][0], p["source_path_ids"].iloc[k][0]

    picks = [first_abf_text(s) for s in range(12)]
    assert {t for t, _ in picks} == {"walk past the piano", "walk past the fridge"}
    assert {src for _, src in picks} == {1, 2}
    assert first_abf_text(5) == first_abf_text(5)
    # Both texts are distinct pairs of the one trajectory; a-b-c / a-b-d are sources.
    p, i, st = mix(SHARE_SPECS, SHARE_COORDS, SHARE_LINKS, n=10)
    assert sorted(map(tuple, p["path"])) == sorted([tuple("abf")] * 2 + [tuple("ebc"), tuple("ebd")])
    assert st["exhausted"] and st["source_trajectory"] > 0


# --------------------------------------------------- grid house: all rules, seeds, bounds

def grid_world(seed=0, n_paths=40):
    rng = np.random.default_rng(seed)
    coords = {f"n{r}{c}": (2.0 * c, 2.0 * r) for r in range(6) for c in range(6)}
    links = [(f"n{r}{c}", f"n{r}{c + 1}") for r in range(6) for c in range(5)]
    links += [(f"n{r}{c}", f"n{r + 1}{c}") for r in range(5) for c in range(6)]
    links += [("n00", "n55")]  # a long edge no inner step may use
    specs = []
    for pid in range(n_paths):
        while True:
            r0, c0, r1, c1 = rng.integers(0, 6, 4)
            if 3 <= abs(r0 - r1) + abs(c0 - c1) <= 6:
                break
        cs = list(range(c0, c1 + (1 if c1 >= c0 else -1), 1 if c1 >= c0 else -1))
        rs = list(range(r0, r1 + (1 if r1 >= r0 else -1), 1 if r1 >= r0 else -1))
        nodes = [f"n{r0}{c}" for c in cs] + [f"n{r}{c1}" for r in rs[1:]]
        if rng.random() < 0.5:  # the other L
            nodes = [f"n{r}{c0}" for r in rs] + [f"n{r1}{c}" for c in cs[1:]]
        instrs = []
        for k in range(2):
            n = len(nodes)
            cuts = sorted(rng.choice(np.arange(2, n), size=min(int(rng.integers(1, 3)), n - 2), replace=False))
            b = [1] + [int(x) for x in cuts] + [n]
            spans = [[b[j], b[j + 1]] for j in range(len(b) - 1)]
            if k == 1:
                spans.append([n, n])  # a zero-edge "stop" span, folded into the last unit
            instrs.append((spans, [f"walk past object{pid}x{k}x{j}" for j in range(len(spans))]))
        specs.append((pid, nodes, instrs))
    return coords, links, specs


def test_grid_all_rules_hold_and_seed_is_deterministic():
    coords, links, specs = grid_world()
    vp, edges = house(coords, links)
    src, ins = sources(specs)
    a = mix_paths(src, ins, vp, edges, 300, 7, pos_filter=keep_all, batch_walks=2048)
    b = mix_paths(src, ins, vp, edges, 300, 7, pos_filter=keep_all, batch_walks=2048)
    c = mix_paths(src, ins, vp, edges, 300, 8, pos_filter=keep_all, batch_walks=2048)
    pd.testing.assert_frame_equal(a[0], b[0])
    pd.testing.assert_frame_equal(a[1], b[1])
    assert not a[1]["text"].equals(c[1]["text"])
    assert len(a[0]) == 300 and not a[2]["exhausted"]
    assert check_pairs(a[0], a[1], src, vp, edges) == 300
    assert not pd.DataFrame({"p": a[0]["path"].map(tuple), "t": a[1]["text"]}).duplicated().any()
    # Mixing really mixes: most pairs draw on more than one source path.
    assert (a[0]["source_path_ids"].map(lambda s: len(set(s))) > 1).mean() > 0.5
    # The zero-edge stop spans were folded into the preceding unit's text.
    assert any(len(ss[-1]) == 2 and ss[-1][1][0] == ss[-1][1][1] for ss in a[1]["source_spans"])


def test_sources_read_back_from_parquet_give_the_same_pairs(tmp_path):
    """Parquet hands lists back as numpy arrays; mixing must not care."""
    from pipeline.dataset.importer import ARROW_SCHEMAS as CANON

    coords, links, specs = grid_world(3)
    vp, edges = house(coords, links)
    src, ins = sources(specs)
    pq.write_table(pa.Table.from_pandas(src, schema=CANON["paths"], preserve_index=False), tmp_path / "p.parquet")
    pq.write_table(pa.Table.from_pandas(ins, schema=CANON["instructions"], preserve_index=False), tmp_path / "i.parquet")
    src2, ins2 = pd.read_parquet(tmp_path / "p.parquet"), pd.read_parquet(tmp_path / "i.parquet")
    assert isinstance(ins2["chunk_view"].iloc[0], np.ndarray)
    a = mix_paths(src, ins, vp, edges, 100, 1, pos_filter=keep_all, batch_walks=1024)
    b = mix_paths(src2, ins2, vp, edges, 100, 1, pos_filter=keep_all, batch_walks=1024)
    assert a[0]["path"].tolist() == b[0]["path"].tolist()
    assert a[1]["text"].tolist() == b[1]["text"].tolist()


def test_length_bounds():
    coords, links, specs = grid_world(1)
    vp, edges = house(coords, links)
    src, ins = sources(specs)
    p, i, st = mix_paths(src, ins, vp, edges, 200, 0, pos_filter=keep_all, batch_walks=2048,
                         min_length=9.0, max_length=13.0)
    assert len(p) > 0
    assert p["distance"].between(9.0 - 1e-9, 13.0 + 1e-9).all()
    check_pairs(p, i, src, vp, edges, min_length=9.0, max_length=13.0)
    # Nothing in this house reaches 40 m without a loop: an empty, exhausted result.
    p, i, st = mix_paths(src, ins, vp, edges, 10, 0, pos_filter=keep_all, batch_walks=512,
                         min_length=40.0, max_length=50.0)
    assert len(p) == 0 and st["exhausted"] and list(p.columns)[:6] == ["split", "path_id", "scan", "path",
                                                                        "heading", "distance"]


# ------------------------------------------------------------------ micro-instructions

def test_pos_filter_and_zero_edge_folding():
    p, i = sources([(1, "abcd", [([[1, 2], [2, 3], [3, 4], [4, 4], [4, 4]],
                                  ["walk past the sofa", "wait there", "go to the door", "stop at the chair", "wait"])])])
    drop = lambda texts: np.array(["wait" not in t for t in texts])
    micro, counts = build_micro_instructions(p, i, drop)
    assert counts["micro_total"] == 5 and counts["micro_pos_dropped"] == 2
    assert micro["text"].tolist() == ["walk past the sofa", "go to the door stop at the chair"]
    assert micro["spans"].tolist() == [[[1, 2]], [[3, 4], [4, 4]]]
    assert micro["nodes"].tolist() == [tuple("ab"), tuple("cd")]


def test_default_pos_filter_is_spacy_noun_and_verb():
    keep = spacy_pos_filter(["walk past the table", "wait there", "turn left", "go up the stairs"])
    assert keep.tolist() == [True, False, False, True]


# -------------------------------------------------------------------------- bad input

def test_short_path_is_a_counted_skip():
    specs = ADJ_SPECS + [(9, "a", [([[1, 1]], ["stand by the sofa"])])]
    p, i, st = mix(specs, ADJ_COORDS, ADJ_LINKS)
    assert st["skipped_short_path"] == 1
    assert trajectories(p) == {tuple("abe"), tuple("dbc")}


def test_missing_chunk_view_is_a_clear_error():
    vp, edges = house(ADJ_COORDS, ADJ_LINKS)
    p, i = sources([(1, "abc", [(None, ["walk to the hall"])]), (2, "dbe", [(None, ["walk"])])])
    with pytest.raises(InputError) as e:
        mix_paths(p, i, vp, edges, 5, 0, pos_filter=keep_all)
    assert e.value.field == "chunk_view" and "AlignSubInstructions" in str(e.value)
    # One annotated instruction is enough; the rest are counted.
    p, i = sources(ADJ_SPECS + [(3, "abe", [(None, ["x"])])])
    _, _, st = mix_paths(p, i, vp, edges, 5, 0, pos_filter=keep_all, batch_walks=256)
    assert st["skipped_no_chunk_view"] == 1


def test_bad_span_and_bad_hop_name_the_record():
    vp, edges = house(ADJ_COORDS, ADJ_LINKS)
    p, i = sources([(1, "abc", [([[1, 2], [2, 5]], ["walk to the hall", "stop at the desk"])])])
    with pytest.raises(InputError) as e:
        mix_paths(p, i, vp, edges, 5, 0, pos_filter=keep_all)
    assert e.value.record == "1_0" and e.value.field == "chunk_view"
    p, i = sources([(1, "ac", [([[1, 2]], ["walk to the hall"])])])
    with pytest.raises(InputError) as e:
        mix_paths(p, i, vp, edges, 5, 0, pos_filter=keep_all)
    assert e.value.record == 1 and e.value.field == "path" and "a -> c" in str(e.value)


# ----------------------------------------------------------------------- stats, export

def test_stats_and_r2r_export_round_trip(tmp_path):
    from pipeline.dataset.r2r_json import read_fgr2r

    coords, links, specs = grid_world(2)
    vp, edges = house(coords, links)
    src, ins = sources(specs)
    p, i, st = mix_paths(src, ins, vp, edges, 50, 0, pos_filter=keep_all, batch_walks=2048, split="pm")
    s = st["summary"]
    assert s["pairs"] == {"ours": 50, "paper": 162_000}
    assert s["views_per_trajectory"]["ours"] == pytest.approx(p["path"].map(len).mean())
    assert s["mean_path_length_m"]["paper"] == 14.4 and s["words_per_instruction"]["paper"] == 82.0
    assert list(stats_table(s).columns) == ["metric", "ours", "paper"]
    assert mix_stats(p, i) == s
    # The provenance columns survive Parquet with the module's schemas.
    for df, name in ((p, "paths"), (i, "instructions")):
        pq.write_table(pa.Table.from_pandas(df, schema=ARROW_SCHEMAS[name], preserve_index=False),
                       tmp_path / f"{name}.parquet")
    back = pq.read_table(tmp_path / "instructions.parquet").to_pylist()
    assert [r["source_spans"] for r in back] == i["source_spans"].tolist()
    assert pq.read_table(tmp_path / "paths.parquet").column("source_path_ids").to_pylist() == p["source_path_ids"].tolist()
    f = write_r2r_json(p, i, tmp_path / "PM.json")
    rp, ri = read_fgr2r(f, "pm")
    assert rp["path"].tolist() == p["path"].tolist()
    assert ri["chunk_view"].tolist() == i["chunk_view"].tolist()
    assert ri["sub_instructions"].tolist() == i["sub_instructions"].tolist()


# ------------------------------------------------------------------------- real data

@pytest.fixture(scope="module")
def val_seen():
    if not (DATA / "FGR2R" / "FGR2R_val_seen.json").is_file():
        pytest.skip(f"{DATA} not present")
    from pipeline.dataset.connectivity import read_connectivity
    from pipeline.dataset.r2r_json import read_fgr2r

    p, i = read_fgr2r(DATA / "FGR2R" / "FGR2R_val_seen.json", "val_seen")
    vp, edges = read_connectivity(DATA / "connectivity", sorted(p["scan"].unique()))
    return p, i, vp, edges


def test_real_val_seen_pairs_obey_every_rule(val_seen):
    p, i, vp, edges = val_seen
    mp, mi, st = mix_paths(p, i, vp, edges, 1500, 0, batch_walks=16384)  # default spaCy filter
    assert st["micro_pos_dropped"] > 0 and st["skipped_no_chunk_view"] == 1
    assert len(mp) == 1500
    assert check_pairs(mp, mi, p, vp, edges) == 1500
    assert mp["scan"].nunique() > 10


def test_join_micro_writes_r2r_style_text():
    parts = ["walk out of the bedroom", "turn left ", "stop at the sink."]
    assert path_mixing.join_micro(parts) == "Walk out of the bedroom, turn left, stop at the sink."
    assert path_mixing.join_micro(parts, "space") == "walk out of the bedroom turn left  stop at the sink."
    assert path_mixing.join_micro([]) == ""
