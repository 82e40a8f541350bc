"""Landmark grounding scores on hand-counted sentences."""
import pandas as pd
import pytest

from pipeline.evaluation import landmarks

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
