"""Floor speakers (pipeline.evaluation.floors, tasks.floors.Floors): the constant "medoid" choice, turn
symbols on a hand-made graph, retrieval and its tie-breaks, the edit distance against a plain
Python DP, the generations schema, determinism, bad input, the stage on a tiny embedded world
and both floors scored on real R2R val_unseen."""
import numpy as np
import pandas as pd
import pytest

from pipeline.evaluation import floors
from pipeline.dataset.connectivity import edge_geometry
from pipeline.errors import InputError
from pipeline_env import DATA, TINY_WORLD, luigi_cmd, write_cfg

TYPICAL = "walk down the hall and stop at the door"
TRAIN_TEXTS = ["walk down the hall", "stop at the door", "walk down the hall and stop", "and stop at the door",
               TYPICAL, "purple elephants juggle xylophones", "down the hall at the door"]


def _train_instructions(texts=TRAIN_TEXTS):
    return pd.DataFrame({"split": "train", "instr_id": [f"{i}_0" for i in range(len(texts))],
                         "path_id": list(range(len(texts))), "text": texts})


def test_constant_picks_the_obviously_typical_instruction_whatever_the_input_order():
    ins = _train_instructions()
    c = floors.constant_choice(ins, sample_size=100, seed=0)
    assert c["text"] == TYPICAL and c["instr_id"] == "4_0" and c["sample_size"] == len(TRAIN_TEXTS)
    shuffled = floors.constant_choice(ins.sample(frac=1.0, random_state=3), sample_size=100, seed=0)
    assert shuffled == c
    # a small seeded sample still never picks the outlier, and the same seed gives the same choice
    small = [floors.constant_choice(ins, sample_size=3, seed=s)["text"] for s in range(5)]
    assert "purple elephants juggle xylophones" not in small
    assert floors.constant_choice(ins, sample_size=3, seed=1) == floors.constant_choice(ins, sample_size=3, seed=1)


def test_set_f1_matches_a_brute_force_count():
    rng = np.random.default_rng(0)
    sets = [np.unique(rng.integers(0, 60, rng.integers(0, 12))) for _ in range(200)]
    sample = np.sort(rng.choice(200, 40, replace=False))
    got = floors._set_f1_to_sample(sets, sample, chunk=37)
    for i in range(0, 200, 3):
        for c, j in enumerate(sample):
            n = len(sets[i]) + len(sets[j])
            want = 2 * len(np.intersect1d(sets[i], sets[j])) / n if n else 0.0
            assert got[i, c] == pytest.approx(want, abs=1e-6)


# A hand-made house: x to the right, y forward, z up. From A facing +y (heading 0):
# A->B straight ahead, B->C to the left (-x), C->D to the right (back to +y), D->E up stairs.
POS = {"A": (0, 0, 0), "B": (0, 2, 0), "C": (-2, 2, 0), "D": (-2, 4, 0), "E": (-2, 6, 1.5),
       "F": (2, 2, 0), "G": (0, -2, 0), "H": (1.2, 3.6, 0)}


def _edges(pos=POS, scan="s1"):
    names = list(pos)
    pairs = [(a, b) for a in names for b in names if a != b]
    src = np.array([pos[a] for a, _ in pairs], float)
    dst = np.array([pos[b] for _, b in pairs], float)
    dist, head, elev = edge_geometry(src, dst)
    return pd.DataFrame({"scan": scan, "src": [a for a, _ in pairs], "dst": [b for _, b in pairs],
                         "distance": dist, "heading": head, "elevation": elev})


def _paths(rows, split="train", scan="s1"):
    edges = _edges()
    out = []
    for pid, path, heading in rows:
        d = sum(float(edges[(edges.src == a) & (edges.dst == b)].distance.iloc[0]) for a, b in zip(path, path[1:]))
        out.append({"split": split, "path_id": pid, "scan": scan, "path": path, "heading": heading, "distance": d})
    return pd.DataFrame(out)


def test_turn_symbols_left_right_straight_and_up_stairs():
    p = _paths([(1, ["A", "B", "C", "D", "E"], 0.0),
                (2, ["A", "B", "F"], 0.0),             # straight, then right
                (3, ["A", "G"], 0.0),                  # turn around
                (4, ["B", "H"], 0.0),                  # ~37 degrees right: slight right
                (5, ["A", "B"], np.pi / 2)])           # facing +x, the first move is a left turn
    sym = floors.turn_symbols(p, _edges())
    names = [[floors.symbol_name(int(s)) for s in q] for q in sym]
    assert names == [["straight", "left", "right", "straight+up"], ["straight", "right"], ["around"],
                     ["slight_right"], ["left"]]
    assert all(q.dtype == np.int8 for q in sym)


def test_a_hop_that_is_not_an_edge_names_the_path():
    p = _paths([(7, ["A", "B"], 0.0)])
    p.at[0, "path"] = ["A", "Z"]
    with pytest.raises(InputError, match="7"):
        floors.turn_symbols(p, _edges())


def test_edit_distance_matrix_matches_a_python_dp():
    def lev(a, b):
        d = list(range(len(b) + 1))
        for i, x in enumerate(a, 1):
            prev, d[0] = d[0], i
            for j, y in enumerate(b, 1):
                prev, d[j] = d[j], min(d[j] + 1, d[j - 1] + 1, prev + (x != y))
        return d[-1]

    rng = np.random.default_rng(1)
    a = [rng.integers(0, 4, rng.integers(0, 9)).astype(np.int8) for _ in range(30)]
    b = [rng.integers(0, 4, rng.integers(0, 7)).astype(np.int8) for _ in range(25)]
    got = floors.edit_distance_matrix(a, b, chunk=7)
    assert got.tolist() == [[lev(list(x), list(y)) for y in b] for x in a]


def test_retrieval_picks_the_same_pattern_then_nearest_distance_then_smallest_id():
    train = _paths([(10, ["A", "B", "F"], 0.0),          # straight, right
                    (11, ["A", "B", "C", "D"], 0.0),     # straight, left, right (4 m + 2 m + 2 m)
                    (12, ["G", "A", "B"], np.pi),        # straight, around
                    (13, ["A", "B", "C", "D", "E"], 0.0)])
    ev = _paths([(1, ["A", "B", "C", "D"], 0.0), (2, ["A", "B", "F"], 0.0)], split="val_unseen")
    hit = floors.retrieve(ev, train, _edges())
    assert hit.train_path_id.tolist() == [11, 10] and hit.edit_distance.tolist() == [0, 0]
    # same pattern twice: the nearer path distance wins, and on a tie the smaller path id
    twin = _paths([(20, ["A", "B", "F"], 0.0)])
    twin["distance"] = ev.distance.iloc[1] + 5.0
    assert floors.retrieve(ev.iloc[[1]], pd.concat([twin, train]), _edges()).train_path_id.tolist() == [10]
    twin["distance"] = train.distance.iloc[0]
    twin["path_id"] = 5
    assert floors.retrieve(ev.iloc[[1]], pd.concat([train, twin]), _edges()).train_path_id.tolist() == [5]


def _tables():
    train = _paths([(10, ["A", "B", "F"], 0.0), (11, ["A", "B", "C", "D"], 0.0), (12, ["G", "A", "B"], np.pi)])
    ev = pd.concat([_paths([(1, ["A", "B", "C", "D"], 0.0), (2, ["A", "B", "F"], 0.0)], split="val_unseen"),
                    _paths([(1, ["A", "B", "F"], 0.0), (3, ["D", "C"], 0.0)], split="val_seen")])
    texts = {10: ["turn right at the end", "go right"], 11: ["walk down the hall and stop at the door", "x"],
             12: ["turn around and walk down the hall and stop"]}
    rows = [{"split": "train", "instr_id": f"{p}_{k}", "path_id": p, "text": t}
            for p, ts in texts.items() for k, t in enumerate(ts)]
    rows += [{"split": s, "instr_id": f"{p}_{k}", "path_id": p, "text": f"ref {s} {p} {k}"}
             for s, p in [("val_unseen", 1), ("val_unseen", 2), ("val_seen", 1)] for k in (1, 0)]
    return pd.concat([train, ev], ignore_index=True), pd.DataFrame(rows)[::-1]


def test_floor_generations_schema_and_determinism():
    paths, ins = _tables()
    res = floors.floor_generations(paths, ins, _edges(), ["val_seen", "val_unseen"], sample_size=10)
    g = res["generations"]
    assert list(g.columns) == floors.GENERATION_COLUMNS
    # val_seen path 3 has no instruction: not a target (as Generate, which decodes instruction items)
    assert g.groupby(["model", "split"]).size().to_dict() == {
        ("floor_constant", "val_seen"): 1, ("floor_constant", "val_unseen"): 2,
        ("floor_retrieval", "val_seen"): 1, ("floor_retrieval", "val_unseen"): 2}
    assert set(g.instr_id) == {"1_0", "2_0"} and set(g.decoding) == {"constant", "retrieval"}
    assert g[g.model == "floor_constant"].text.nunique() == 1
    r = g[(g.model == "floor_retrieval") & (g.split == "val_unseen")].set_index("path_id").text
    assert r[1] == "walk down the hall and stop at the door" and r[2] == "turn right at the end"  # first instructions
    assert res["retrieval"].train_instr_id.tolist() == ["10_0", "11_0", "10_0"]
    again = floors.floor_generations(paths.sample(frac=1.0, random_state=1), ins, _edges(),
                                     ["val_seen", "val_unseen"], sample_size=10)
    pd.testing.assert_frame_equal(again["generations"], g)
    assert again["constant"] == res["constant"]


def test_floor_generations_without_train_instructions_is_an_input_error():
    paths, ins = _tables()
    with pytest.raises(InputError, match="train split"):
        floors.floor_generations(paths, ins[ins.split != "train"], _edges(), ["val_unseen"])


def test_floors_stage_on_a_tiny_embedded_world(tmp_path):
    write_cfg(tmp_path, TINY_WORLD)
    luigi_cmd(tmp_path, "Floors")
    ds = tmp_path / "artifacts" / "synthetic"
    g = pd.read_parquet(ds / "floors" / "generations.parquet")
    paths = pd.concat([pd.read_parquet(ds / "import" / "paths.parquet"), pd.read_parquet(ds / "r4r" / "paths.parquet")])
    ins = pd.concat([pd.read_parquet(ds / "import" / "instructions.parquet"),
                     pd.read_parquet(ds / "r4r" / "instructions.parquet")])
    assert list(g.columns) == floors.GENERATION_COLUMNS
    assert set(g.model) == {"floor_constant", "floor_retrieval"}
    evaluated = {s for s in paths.split.unique() if s != "train"}
    assert set(g.split) == evaluated & set(ins.split)
    for (m, s), part in g.groupby(["model", "split"]):
        assert set(part.path_id) == set(ins[ins.split == s].path_id), (m, s)
    train_texts = set(ins[ins.split == "train"].text)
    assert set(g.text) <= train_texts


@pytest.mark.skipif(not (DATA / "R2R" / "R2R_val_unseen.json").exists(), reason="no R2R data")
def test_floors_on_r2r_val_unseen_land_near_the_issue_figures():
    from pipeline.dataset import importer as dataset_io
    from pipeline.evaluation import scoring
    from pipeline.evaluation.scoring import tables

    t = dataset_io.import_dataset(DATA, ["train", "val_unseen"])
    res = floors.floor_generations(t["paths"], t["instructions"], t["edges"], ["val_unseen"])
    refs = tables.references_from_instructions(t["instructions"], "val_unseen")
    got = {}
    with scoring.Scorer(["BLEU", "CIDEr"], tokenizer="r2r") as scorer:
        for m in ("floor_constant", "floor_retrieval"):
            hyps = tables.hypotheses_from_generations(res["generations"], m, "val_unseen")
            s = scorer.score(hyps, refs)
            got[m] = {"BLEU-4": 100 * s["BLEU-4"].value, "CIDEr": 100 * s["CIDEr"].value}
    print("floors on R2R val_unseen (x100):", got, "constant:", res["constant"]["text"])
    # Issue 5: constant BLEU-4 7.1 / CIDEr 4.5, retrieval 8.8 / 7.6 (its constant instruction is
    # unknown). Ours should be at least as strong (the medoid is a well-chosen constant), and
    # far below the published trained speakers (BLEU-4 26-34, CIDEr 38-46): a floor that came
    # close to those would mean references leaked in.
    for m, (bleu, cider) in {"floor_constant": (7.1, 4.5), "floor_retrieval": (8.8, 7.6)}.items():
        assert bleu - 1.5 <= got[m]["BLEU-4"] <= 20.0, (m, got[m])
        assert cider - 1.5 <= got[m]["CIDEr"] <= 25.0, (m, got[m])
    assert res["retrieval"].edit_distance.mean() < 1.5  # most val paths have a near-identical train pattern


def test_report_lists_floor_rows_after_the_trained_model_labelled_not_learnt(tmp_path):
    from pipeline.report import ReportInputs, build_report
    from tasks.report import Report

    task = Report(models=["sas"])
    assert task.floor_models() == ["floor_constant", "floor_retrieval"]  # [Score] floors default
    rows = [{"model": m, "split": s, "metric": k, "value": v, "n": 783, "note": "tokenizer=r2r"}
            for m, v in (("sas", 0.3), ("floor_constant", 0.15), ("floor_retrieval", 0.11))
            for s in ("val_seen", "val_unseen") for k in ("BLEU-4", "CIDEr", "METEOR", "ROUGE-L", "SPICE")]
    labels = {m: f"{m} — floor (not learnt)" for m in task.floor_models()}
    build_report(ReportInputs(dataset="r2r", scores=pd.DataFrame(rows), model_labels=labels), tmp_path)
    md = (tmp_path / "report.md").read_text()
    table1 = md[md.index("Table 1"):]
    lines = [ln for ln in table1.splitlines() if ln.startswith("| sas ") or "floor (not learnt)" in ln][:3]
    assert [ln.split("|")[1].strip() for ln in lines] == [
        "sas", "floor_constant — floor (not learnt)", "floor_retrieval — floor (not learnt)"]
    assert "| 15.0 |" in lines[1] or " 15.0 " in lines[1]
