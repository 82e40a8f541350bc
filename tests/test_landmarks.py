"""Landmark grounding scores on hand-counted sentences."""
import pandas as pd
import pytest

from pipeline import landmarks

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
    assert landmarks.landmark_scores(gens, paths, visible, CLASSES, ref_named=named) == r
