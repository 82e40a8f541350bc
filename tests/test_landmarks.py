"""Landmark grounding scores on hand-counted sentences; the human ceiling; the real-R2R vocabulary."""
from pathlib import Path

import pandas as pd
import pytest

from pipeline.evaluation import landmarks

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

CLASSES = ["bed", "coffee table", "lamp", "sink", "table"]


def test_landmark_scores_hand_counted():
    paths = pd.DataFrame({"path_id": [1, 2], "scan": "s", "path": [["a", "b"], ["c"]]})
    visible = {("s", "a"): {"bed"}, ("s", "b"): {"coffee table", "lamp"}, ("s", "c"): {"sink"}}
    refs = pd.DataFrame({"path_id": [1, 1, 2], "text": ["Walk past the bed to the lamp.",
                                                         "Go by the coffee table.", "Stop at the sink."]})
    gens = pd.DataFrame({"path_id": [1, 2], "text": ["Pass the beds and the coffee table, stop by the sink.",
                                                     "Stop at the table."]})
    # mentions: path 1 -> bed (plural folded), coffee table (two words, not "table"), sink; path 2 -> table
    # visible mentions: bed, coffee table -> 2 of 4 (sink is not on path 1, table not on path 2)
    # worth naming: path 1 {bed, lamp, coffee table} & visible, path 2 {sink}: 4; named: bed, coffee table
    named = landmarks.reference_mentions(refs, CLASSES)
    assert named == {1: {"bed", "lamp", "coffee table"}, 2: {"sink"}}
    r = landmarks.landmark_scores(gens, paths, visible, CLASSES, references=refs)
    assert r["landmark_precision"] == pytest.approx(2 / 4)
    assert r["landmark_recall"] == pytest.approx(2 / 4)
    assert r["mentions_per_instruction"] == pytest.approx(4 / 2) and r["n"] == 2
    # named by a reference of the same path: bed, coffee table (path 1; sink is path 2's) -> 2 of 4
    assert r["landmark_ref_precision"] == pytest.approx(2 / 4)
    assert landmarks.landmark_scores(gens, paths, visible, CLASSES, ref_named=named) == r


# ---------------------------------------------------------------- turns, rooms, stop word
def test_grounding_scores_hand_counted():
    from pipeline.evaluation.scoring import grounding
    refs = pd.DataFrame({"path_id": [1, 1, 2], "text": [
        "Turn left and walk through the hallway into the kitchen. Stop at the sink.",
        "Go left, then slightly right into the bathroom and stop by the sink.",
        "Turn around and enter the living room. Wait by the sofa."]})
    gens = pd.DataFrame({"path_id": [1, 2], "text": [
        "Turn left, then turn slightly right into the restroom and stop at the sink.",
        "Turn right and walk into the family room and the office. Stop by the lamp."]})
    # path 1: turns [left, slight_right] = reference 2's; rooms {bathroom} (restroom folded):
    #   P 1/1, R 1/3 of {hallway, kitchen, bathroom}; last room bathroom = ref 2's last; stop "sink" ok
    # path 2: first turn right vs around: wrong; rooms {living room, office}: P 1/2, R 1/1;
    #   last room office != living room; stop "lamp" vs "sofa": wrong
    r = grounding.grounding_scores(gens, refs)
    assert r["n"] == 2
    assert r["first_turn"] == pytest.approx(0.5) and r["turn_sequence"] == pytest.approx(0.5)
    assert r["room_precision"] == pytest.approx((1 + 0.5) / 2)
    assert r["room_recall"] == pytest.approx((1 / 3 + 1) / 2)
    assert r["final_room"] == pytest.approx(0.5) and r["stop_word"] == pytest.approx(0.5)
    # the references themselves (first per path) agree with themselves on everything
    first = refs.drop_duplicates("path_id")
    self_r = grounding.grounding_scores(first, refs)
    assert self_r["first_turn"] == 1 and self_r["turn_sequence"] == 1 and self_r["stop_word"] == 1
    with pytest.raises(ValueError, match="path 3"):
        grounding.grounding_scores(pd.DataFrame({"path_id": [3], "text": ["go"]}), refs)
    with pytest.raises(ValueError, match="lacks columns"):
        grounding.grounding_scores(gens.rename(columns={"text": "instruction"}), refs)


# ---------------------------------------------------------------- the human ceiling and real R2R
def test_human_ceiling_on_a_toy_case():
    paths = pd.DataFrame({"path_id": [1, 2], "scan": "s", "path": [["a", "b"], ["c"]]})
    visible = {("s", "a"): {"bed"}, ("s", "b"): {"lamp"}, ("s", "c"): {"sink", "table"}}
    refs = pd.DataFrame({"path_id": [1, 1, 2, 2], "text": [
        "Walk past the bed to the lamp.", "Pass the bed and stop by the lamp.",
        "Stop at the sink.", "Go to the sink by the table."]})
    # a speaker that names one visible object and one that is not there; one that names the wrong
    # objects; one that names none (NaN precision)
    gens = {"good": ["Pass the bed.", "Stop at the sink by the lamp."],
            "blind": ["Walk past the sink.", "Stop by the bed."],
            "silent": ["Walk forward.", "Stop."]}
    h = landmarks.human_landmark_scores(refs, paths, visible, CLASSES)
    # each reference against the other of its path: path 1 both name {bed, lamp}; path 2: {sink} vs
    # {sink, table} -> recall (2 + 2 + 1 + 1) / (2 + 2 + 2 + 1); every mention visible
    assert h["landmark_precision"] == 1 and h["n"] == 4
    assert h["landmark_recall"] == pytest.approx(6 / 7)
    assert h["landmark_ref_precision"] == pytest.approx(6 / 7)
    for name, texts in gens.items():
        r = landmarks.landmark_scores(pd.DataFrame({"path_id": [1, 2], "text": texts}), paths, visible, CLASSES,
                                      references=refs)
        for k in ("landmark_precision", "landmark_recall", "landmark_ref_precision"):
            assert not r[k] > h[k], (name, k)  # NaN (nothing named) is no better either
    # one reference per path: nothing to hold it to
    assert landmarks.human_landmark_scores(refs.drop_duplicates("path_id"), paths, visible, CLASSES)["n"] == 0


def test_reverie_vocabulary_synonyms_and_left_out_names():
    from pipeline.perception import reverie

    mapping = reverie.read_category_mapping(DATA / "matterport" / "category_mapping.tsv")
    det = pd.DataFrame({"scan": "s", "viewpoint": ["a", "a", "b", "b", "b"],
                        "class_name": ["sofa", "dining chair", "picture", "stair", "door"]})
    classes, terms, key_of = landmarks.reverie_vocabulary(mapping, det)
    vis = landmarks.visible_keys(det, key_of)
    assert vis == {("s", "a"): {"sofa", "chair"}, ("s", "b"): {"picture", "stairs", "door"}}
    assert {"sofa", "chair", "picture", "stairs"} <= set(classes) and "door" not in classes
    # raw-label synonyms, compound categories and plurals meet on one key
    names = landmarks._names(classes, terms)
    toks = "walk past the couch and the dining chairs , up the steps to the paintings".split()
    assert landmarks._mentions(toks, names) == ["sofa", "chair", "stairs", "picture"]
    # left out: doors (REVERIE rarely lists them, "glass doors" is not "glass"), rooms, verbs
    toks = "go through the glass doors into the kitchen , stand by the bathroom".split()
    assert landmarks._mentions(toks, names) == []
    assert terms["doorway"] is None and terms["stand"] is None and terms["bathroom"] is None


@pytest.mark.skipif(not (DATA / "REVERIE" / "BBox").is_dir(), reason="../shared/data/REVERIE not present")
def test_score_landmark_rows_on_r2r(tmp_path):
    """Score._landmarks on dataset = r2r: REVERIE's boxes along the path, the models' rows and the human
    ceiling once (with the first seed), for val_seen and val_unseen."""
    import json

    import tasks  # noqa: F401
    from pipeline.dataset import connectivity
    from pipeline.perception import reverie
    from tasks.evaluation import Score
    from test_rooms import luigi_config

    scans = ["17DRP5sb8fy", "8194nk5LbLH"]  # a val_seen and a val_unseen house
    vps, _ = connectivity.read_connectivity(DATA / "connectivity", scans)
    mapping = reverie.read_category_mapping(DATA / "matterport" / "category_mapping.tsv")
    det = pd.concat([reverie.to_detections(reverie.read_scan_boxes(DATA / "REVERIE" / "BBox", s, vps[vps.scan == s])[0],
                                           mapping)[0] for s in scans], ignore_index=True)
    recs = [dict(r, split=sp) for sp in ("val_seen", "val_unseen")
            for r in json.loads((DATA / "R2R" / f"R2R_{sp}.json").read_text()) if r["scan"] in scans]
    paths = pd.DataFrame({"split": [r["split"] for r in recs], "path_id": [r["path_id"] for r in recs],
                          "scan": [r["scan"] for r in recs], "path": [r["path"] for r in recs]})
    refs = pd.DataFrame([{"split": r["split"], "path_id": r["path_id"], "text": t}
                         for r in recs for t in r["instructions"]])
    d = {k: tmp_path / k for k in ("import", "r4r", "boxes")}
    for p in d.values():
        p.mkdir()
    paths.to_parquet(d["import"] / "paths.parquet")
    paths.iloc[:0].to_parquet(d["r4r"] / "paths.parquet")
    det.to_parquet(d["boxes"] / "detections.parquet")
    # a speaker that copies the first reference, and one that names a class the houses have but
    # the path does not pass
    classes, terms, key_of = landmarks.reverie_vocabulary(mapping, det)
    vis = landmarks.visible_keys(det, key_of)
    name_of = {k: n for n, k in sorted(terms.items(), reverse=True) if k is not None and " " not in n}
    absent = [sorted(set(name_of) - set().union(*[vis.get((sc, v), set()) for v in pa]))[0]
              for sc, pa in zip(paths.scan, paths.path)]
    first = refs.drop_duplicates("path_id")
    gens = pd.concat([first.assign(model="copy"), paths[["split", "path_id"]].assign(
        model="blind", text=[f"walk past the {name_of[k]} and stop ." for k in absent])])
    cfg = tmp_path / "r2r.cfg"
    cfg.write_text(f"[dataset]\nname = r2r\ndata_dir = {DATA}\nroot = {tmp_path}\n"
                   "[PrecomputeBoxes]\nbackend = reverie\n[Score]\nseeds = [3, 1]\n")
    with luigi_config(cfg):
        s = Score()
        assert "boxes" in s.requires() and "world" not in s.requires()
        ctx = s._landmark_context(d)
        rows = s._landmarks(ctx, gens.assign(seed=1), refs)
        later = s._landmarks(ctx, gens.assign(seed=3), refs)
    assert set(rows["model"]) == {"copy", "blind", "human"} and "human" not in set(later["model"])
    assert set(rows["split"]) == {"val_seen", "val_unseen"} and rows["note"].str.contains("REVERIE").all()
    v = rows.set_index(["model", "split", "metric"])["value"]
    for sp in ("val_seen", "val_unseen"):
        assert 0 < v["human", sp, "landmark_precision"] < 1 and v["human", sp, "mentions_per_instruction"] > 0
        for k in ("landmark_precision", "landmark_recall", "landmark_ref_precision"):
            assert v["human", sp, k] >= v["blind", sp, k]
        assert v["blind", sp, "landmark_precision"] == 0 and v["blind", sp, "mentions_per_instruction"] == 1
