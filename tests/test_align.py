"""Sub-instruction chunking and viewpoint-span alignment (pipeline.language.align)."""
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.language.align import (AlignParams, align_chunks, align_split, best_spans, chunk_cues,
                            chunk_instruction, chunk_texts, evaluate_alignment, path_geometry,
                            span_scores, uniform_spans)
from pipeline.errors import InputError
from pipeline.language.nlp import load_nlp

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
FGR2R = DATA / "FGR2R" / "FGR2R_val_seen.json"


@pytest.fixture(scope="module")
def nlp():
    return load_nlp()


def test_chunker_cuts_where_fgr2r_does(nlp):
    texts = [
        "Exit the bedroom, cross the room to the left and stop near the room divider on the left.",
        "Turn right and walk down the hallway and enter the third door on your right.",
        "Stop and wait there.",
        "After walking into the bigger room, turn left.  Walk a few steps.",
        "Walk down the hall, then turn left and wait by the door.",
        "",
    ]
    assert chunk_texts(texts, nlp) == [
        ["Exit the bedroom", "cross the room to the left",
         "and stop near the room divider on the left."],
        ["Turn right and walk down the hallway", "and enter the third door on your right."],
        ["Stop and wait there."],
        ["After walking into the bigger room, turn left.", "Walk a few steps."],
        ["Walk down the hall", "then turn left and wait by the door."],
        [],
    ]


def test_chunk_instruction_accepts_text_or_doc(nlp):
    text = "Walk out of the bedroom. Walk past the table and stop next to the chair."
    want = ["Walk out of the bedroom.", "Walk past the table", "and stop next to the chair."]
    assert chunk_instruction(text, nlp) == want
    assert chunk_instruction(nlp(text)) == want


def square(turn_at=3, sign=1, n_edges=5):
    """Path north, turning east (sign=1, a right turn) or west when leaving viewpoint turn_at."""
    pts, d = [np.zeros(3)], np.array([0.0, 1.0, 0.0])
    for e in range(1, n_edges + 1):
        if e == turn_at:
            d = np.array([sign * 1.0, 0.0, 0.0])
        pts.append(pts[-1] + d)
    return np.array(pts)


def test_path_geometry_turn_signs_follow_matterport_heading():
    g = path_geometry(square(3, +1), heading=0.0)
    assert g.turn == pytest.approx([0, 0, 90, 0, 0, 0])
    assert path_geometry(square(3, -1), heading=0.0).turn[2] == pytest.approx(-90)
    # Starting heading south, first edge north: a half turn at the first viewpoint.
    assert abs(path_geometry(square(3), heading=np.pi).turn[0]) == pytest.approx(180)
    assert g.cum == pytest.approx([0, 1, 2, 3, 4, 5])
    with pytest.raises(InputError, match="positions"):
        path_geometry(np.zeros((3, 2)))


def test_turn_words_pick_the_matching_turn():
    # Right turn at viewpoint 3, left turn at viewpoint 4: length alone cannot choose.
    P = np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0], [1, 2, 0], [1, 3, 0], [1, 4, 0]], float)
    first = "walk forward past the sofa"
    assert align_chunks([first, "turn right past the table"], P, 0.0) == [[1, 3], [3, 6]]
    assert align_chunks([first, "turn left past the table"], P, 0.0) == [[1, 4], [4, 6]]
    # Where the single turn is decides the boundary.
    for at in (3, 4):
        assert align_chunks([first, "turn right past the table"], square(at), 0.0)[0] == [1, at]


def test_stop_chunks_cover_little_and_stairs_attract_climbs():
    P = square(3, n_edges=6)
    spans = align_chunks(["walk forward", "turn right and walk down the hall", "wait there"],
                         P, 0.0)
    assert spans[0] == [1, 3] and spans[-1][1] - spans[-1][0] <= 1
    climb = np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0], [0, 3, 0], [0, 4, 1], [0, 5, 2],
                      [0, 6, 2]], float)
    spans = align_chunks(["walk forward past the table and the chairs", "go up the stairs",
                          "stop"], climb, 0.0)
    assert spans[1][0] <= 4 and spans[1][1] >= 6  # the 3->5 climb sits in the stairs chunk


def test_spans_are_monotone_and_covering_on_random_inputs():
    rng = np.random.default_rng(0)
    words = ["walk", "turn", "left", "right", "stop", "wait", "down", "the", "hall", "stairs"]
    for _ in range(200):
        L, K = int(rng.integers(1, 9)), int(rng.integers(1, 7))
        P = np.cumsum(rng.normal(size=(L, 3)), axis=0)
        chunks = [" ".join(rng.choice(words, size=int(rng.integers(1, 6)))) for _ in range(K)]
        spans = align_chunks(chunks, P, float(rng.uniform(0, 2 * np.pi)))
        a = np.array(spans)
        assert a.shape == (K, 2) and a[0, 0] == 1 and a[-1, 1] == L
        assert (a[:, 0] <= a[:, 1]).all() and (a[1:, 0] == a[:-1, 1]).all()


def test_dp_finds_the_best_boundaries():
    # Exhaustive check of the dynamic programme on small cases.
    rng = np.random.default_rng(1)
    for _ in range(50):
        K, L = int(rng.integers(1, 4)), int(rng.integers(1, 6))
        S = rng.normal(size=(K, L, L))
        S = np.where(np.arange(L)[:, None] <= np.arange(L)[None], S, -np.inf)
        got = best_spans(S)
        score = lambda spans: sum(S[i, s - 1, e - 1] for i, (s, e) in enumerate(spans))  # noqa
        best = -np.inf
        for cut in np.ndindex(*([L] * (K - 1))):
            b = [0, *cut, L - 1]
            if all(x <= y for x, y in zip(b, b[1:])):
                best = max(best, score([[b[i] + 1, b[i + 1] + 1] for i in range(K)]))
        assert score(got) == pytest.approx(best)


def tables():
    P = square(3)
    vps = pd.DataFrame({"scan": "s", "viewpoint": [f"v{i}" for i in range(len(P))],
                        "x": P[:, 0], "y": P[:, 1], "z": P[:, 2]})
    paths = pd.DataFrame({"split": "train", "path_id": [7], "scan": ["s"],
                          "path": [[f"v{i}" for i in range(len(P))]], "heading": [0.0]})
    ins = pd.DataFrame({
        "split": "train", "instr_id": ["7_0", "7_1", "7_2", "7_3"], "path_id": 7,
        "text": ["Walk forward past the sofa. Turn right past the table.", "ignored",
                 "ignored too", ""],
        "sub_instructions": [[], ["walk forward", "turn right and stop"], ["a", "b"], []],
        "chunk_view": [None, None, [[1, 2], [2, 6]], None],
    })
    return ins, paths, vps


def test_align_split_fills_only_what_is_missing(nlp):
    ins, paths, vps = tables()
    out = align_split(ins, paths, vps, nlp)
    assert out["sub_instructions"].iloc[0] == ["Walk forward past the sofa.",
                                               "Turn right past the table."]
    assert out["chunk_view"].iloc[0] == [[1, 3], [3, 6]]
    assert out["sub_instructions"].iloc[1] == ["walk forward", "turn right and stop"]
    assert out["chunk_view"].iloc[1][0][0] == 1 and out["chunk_view"].iloc[1][-1][1] == 6
    assert out["chunk_view"].iloc[2] == [[1, 2], [2, 6]]
    assert out["sub_instructions"].iloc[3] == [] and out["chunk_view"].iloc[3] is None
    assert out.attrs["align"] == {"kept": 1, "aligned": 1, "chunked": 1, "unchunkable": 1}
    assert ins["chunk_view"].iloc[0] is None  # input untouched


def test_align_split_names_missing_paths_and_viewpoints(nlp):
    ins, paths, vps = tables()
    with pytest.raises(InputError, match="7_0.*path_id"):
        align_split(ins.assign(path_id=8), paths, vps, nlp)
    with pytest.raises(InputError, match="s/v5.*viewpoint"):
        align_split(ins, paths, vps.iloc[:-1], nlp)


@pytest.mark.skipif(not FGR2R.exists(), reason="no shared data")
def test_alignment_against_fgr2r_human_annotation(nlp):
    from pipeline.dataset.importer import read_connectivity, read_fgr2r

    paths, ins = read_fgr2r(FGR2R, "val_seen")
    keep = paths["path_id"].iloc[:100]  # 300 annotated instructions keep the test quick
    paths, ins = paths[paths["path_id"].isin(keep)], ins[ins["path_id"].isin(keep)]
    vps, _ = read_connectivity(DATA / "connectivity", scans=sorted(paths["scan"].unique()))
    r = evaluate_alignment(ins, paths, vps, nlp)
    assert r["n_instructions"] == 300
    assert r["span_acc"] >= 0.75
    assert r["span_exact"] > r["uniform_span_exact"]
    assert r["boundary_mae"] < r["uniform_boundary_mae"]
    assert r["chunk_count_agreement"] >= 0.6
    assert r["e2e_span_acc"] >= 0.75


def test_cues_separate_turns_from_landmarks():
    c = chunk_cues(["turn left at the door on the right", "take a right", "wait there",
                    "go up the stairs", "turn around"])
    assert [[s for s, _ in t] for t in c.turns] == [[-1], [1], [], [], [0]]
    assert c.stop_only.tolist() == [False, False, True, False, False]
    assert c.stairs.tolist() == [False, False, False, True, False]
    S = span_scores(c, path_geometry(square(3)), AlignParams())
    assert S.shape == (5, 6, 6) and np.isneginf(S[:, 3, 2]).all()
    assert uniform_spans(2, 7) == [[1, 4], [4, 7]]
