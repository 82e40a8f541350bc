"""Action parsing (Algorithm 2), spaCy loading, R2R tokenisation and referral counts.

Expected phrases below were checked by reading en_core_web_sm's parse of each sentence
(POS, dependency, head) against the class mapping documented in pipeline/language/actions.py.
"""
import json
from pathlib import Path

import pandas as pd
import pytest

from pipeline.language.actions import KINDS, explode_instructions, parse_actions
from pipeline.errors import InputError
from pipeline.language.nlp import ModelNotInstalled, load_nlp, r2r_tokenize
from pipeline.language.referral import load_vocab, referral_counts, referral_summary

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
EXAMPLE = ("Walk past the television and out of the bedroom. "
           "Turn left and walk up the stairs.")


@pytest.fixture(scope="module")
def nlp():
    return load_nlp()


def phrases(nlp, text, **kw):
    df = pd.DataFrame({"instr_id": ["x"], "sub_idx": [-1], "text": [text]})
    out = parse_actions(df, nlp, **kw)
    return [(r.phrase, r.kind, r.start, r.end) for r in out.itertuples()]


def test_load_nlp_keeps_only_needed_components_and_caches(nlp):
    # attribute_ruler is swapped for its exact fast equivalent (tests/test_nlp.py)
    assert {"tagger", "parser", "fast_attribute_ruler"} <= set(nlp.pipe_names)
    assert "ner" not in nlp.pipe_names and "lemmatizer" not in nlp.pipe_names
    assert load_nlp() is nlp


def test_load_nlp_names_a_missing_model():
    with pytest.raises(ModelNotInstalled, match="no_such_spacy_model_xyz"):
        load_nlp("no_such_spacy_model_xyz")


def test_load_nlp_refuses_to_drop_the_parser():
    with pytest.raises(ModelNotInstalled, match="parser"):
        load_nlp(disable=("parser", "ner"))


def test_r2r_tokenize():
    assert r2r_tokenize("Walk past the TV, then stop.") == ["walk", "past", "the", "tv", "then",
                                                            "stop"]
    assert r2r_tokenize("Don't   go-left!") == ["don", "t", "go", "left"]
    assert r2r_tokenize("  ") == []


def test_paper_example(nlp):
    # walk/VERB + past/ADP; "Turn" is mis-tagged NOUN and "left" VERB(leave) by the model,
    # the imperative correction makes them VERB + ADV; walk/VERB + up/ADP.
    assert phrases(nlp, EXAMPLE) == [
        ("walk past", "intranverb", 0, 2),
        ("turn left", "intranverb", 10, 12),
        ("walk up", "intranverb", 13, 15),
    ]


def test_r2r_sentence_with_objects_and_noun_pairs(nlp):
    text = ("Exit the bedroom and turn left. Go around the corner and down the hallway. "
            "Make a right turn and stop in the doorway on the right. ")
    # exit has dobj "bedroom" -> tranverb, next is DET -> "exit the"; make has dobj "turn";
    # "doorway on" is Algorithm 2's NOUN + ADP pair; "on the right" places a landmark.
    assert phrases(nlp, text) == [
        ("exit the", "tranverb", 0, 2),
        ("turn left", "intranverb", 4, 6),
        ("go around", "intranverb", 7, 9),
        ("make a", "tranverb", 16, 18),
        ("stop in", "intranverb", 21, 23),
        ("doorway on", "noun", 24, 26),
    ]
    assert [p for p, *_ in phrases(nlp, text, nouns=False)] == [
        "exit the", "turn left", "go around", "make a", "stop in"]


def test_r2r_sentence_with_fronted_phrase_and_bare_verb(nlp):
    text = "Exit the bathroom, walk down the hall, and start down the stairs. Stop two steps down. "
    # "stop" has dobj "steps" and is followed by NUM (not in l_pos) -> the verb alone.
    assert phrases(nlp, text) == [
        ("exit the", "tranverb", 0, 2),
        ("walk down", "intranverb", 4, 6),
        ("start down", "tranverb", 10, 12),
        ("stop", "tranverb", 15, 16),
        ("steps down", "noun", 17, 19),
    ]
    # "At the bottom turn ...": "turn" is not clause-initial but is followed by an adverb.
    got = phrases(nlp, "Turn around and go down the stairs. At the bottom turn slightly right.")
    assert got[:3] == [("turn around", "intranverb", 0, 2), ("go down", "intranverb", 3, 5),
                       ("turn slightly", "intranverb", 11, 13)]


def test_direction_words_are_an_optional_extension(nlp):
    text = "Turn slightly left and go past the table."
    assert phrases(nlp, text) == [("turn slightly", "intranverb", 0, 2),
                                  ("left", "direction", 2, 3),
                                  ("go past", "intranverb", 4, 6)]
    assert ("left", "direction", 2, 3) not in phrases(nlp, text, directions=False)


def test_bad_texts_are_counted_not_dropped_silently(nlp):
    df = pd.DataFrame({"instr_id": ["a", "a", "b", "c", "d"], "sub_idx": [-1, 0, -1, -1, -1],
                       "text": ["Walk to the sofa.", "", "走进卧室然后左转", "the kitchen table",
                                None]})
    out = parse_actions(df, nlp)
    assert out.attrs["skipped"] == {"empty": 2, "non_english": 1, "no_verbs": 1}
    assert out.attrs["skipped_keys"]["empty"] == [("a", 0), ("d", -1)]
    assert out.attrs["skipped_keys"]["non_english"] == [("b", -1)]
    assert out.attrs["n_texts"] == 5
    assert set(out["instr_id"]) == {"a"}
    assert list(out.columns) == ["instr_id", "sub_idx", "k", "phrase", "kind", "start", "end"]


def test_bad_input_raises(nlp):
    with pytest.raises(InputError, match="text"):
        parse_actions(pd.DataFrame({"instr_id": ["a"], "sub_idx": [-1]}), nlp)
    with pytest.raises(InputError, match="unique"):
        parse_actions(pd.DataFrame({"instr_id": ["a", "a"], "sub_idx": [-1, -1],
                                    "text": ["go", "stop"]}), nlp)
    with pytest.raises(InputError, match="a/-1.*string"):
        parse_actions(pd.DataFrame({"instr_id": ["a"], "sub_idx": [-1], "text": [3]}), nlp)


def test_explode_instructions_numbers_sub_instructions():
    ins = pd.DataFrame({"instr_id": ["1_0", "1_1"], "text": ["A. B.", "C."],
                        "sub_instructions": [["A.", "B."], []]})
    got = explode_instructions(ins)
    assert list(map(tuple, got[["instr_id", "sub_idx", "text"]].to_numpy())) == [
        ("1_0", -1, "A. B."), ("1_1", -1, "C."), ("1_0", 0, "A."), ("1_0", 1, "B.")]


@pytest.mark.skipif(not (DATA / "R2R" / "R2R_val_seen.json").exists(), reason="no shared data")
def test_spans_index_the_tokenisation_of_real_instructions(nlp):
    items = json.loads((DATA / "R2R" / "R2R_val_seen.json").read_text())[:60]
    df = pd.DataFrame([(f"{it['path_id']}_{k}", -1, t) for it in items
                       for k, t in enumerate(it["instructions"])],
                      columns=["instr_id", "sub_idx", "text"])
    out = parse_actions(df, nlp, batch_size=64)
    assert len(out) > 3 * len(df) and set(out["kind"]) <= set(KINDS)
    texts = dict(zip(df["instr_id"], df["text"]))
    for r in out.itertuples():
        toks = nlp.tokenizer(texts[r.instr_id])
        assert " ".join(t.lower_ for t in toks[r.start:r.end]) == r.phrase
    # k counts 0.. within each text, in token order
    for _, g in out.groupby("instr_id"):
        assert list(g["k"]) == list(range(len(g)))
        assert g["start"].is_monotonic_increasing
    top = out[out["kind"] != "noun"]["phrase"].value_counts()
    assert {"turn left", "turn right"} <= set(top.index[:10])


@pytest.mark.skipif(not (DATA / "genome" / "objects_vocab.txt").exists(), reason="no shared data")
def test_referral_counts_hand_counted(nlp):
    vocab = load_vocab(DATA / "genome" / "objects_vocab.txt")
    assert {"television", "tv", "bedroom", "living room", "stairs"} <= vocab
    assert "left" not in vocab and "end" not in vocab
    df = pd.DataFrame({"instr_id": ["a", "b", "c", "d"], "text": [
        EXAMPLE,
        "Go up the stairs and wait by the couch in the living room.",
        "",
        "走进卧室然后左转",
    ]})
    c = referral_counts(df, nlp, vocab)
    # a: television, bedroom, stairs | walk past, turn left, walk up |
    #    walk past television bedroom turn left walk stairs | 16 words
    # b: stairs, couch, living room | go up, wait by | stairs wait couch living room
    #    ("go" is on spaCy's stop list) | 13 words
    assert c.iloc[0, 1:].tolist() == [3, 3, 8, 16]
    assert c.iloc[1, 1:].tolist() == [3, 2, 5, 13]
    assert c.iloc[2, 1:].tolist() == [0, 0, 0, 0]
    assert c.iloc[3, 1:].isna().all()
    s = referral_summary(c)
    assert s["n_instructions"] == 4 and s["n_counted"] == 3
    assert s["n_objects_total"] == 6 and s["n_actions_total"] == 5
    assert s["n_tokens_mean"] == pytest.approx(29 / 3)


def test_load_vocab_errors(tmp_path):
    with pytest.raises(InputError, match="objects_vocab"):
        load_vocab(tmp_path / "missing.txt")
    f = tmp_path / "v.txt"
    f.write_text("chair\nrefrigerator,fridge\n ,\n")
    with pytest.raises(InputError, match="line 3"):
        load_vocab(f)
    f.write_text("chair\nrefrigerator,fridge\n")
    assert load_vocab(f, rooms=["kitchen"]) == {"chair", "refrigerator", "fridge", "kitchen"}


def test_referral_counts_handle_words_with_four_singular_forms(nlp):
    # "stories" -> stories / story / stori / storie: four candidate forms (a crash on R2R train)
    from pipeline.language import referral

    df = pd.DataFrame({"instr_id": ["a"], "text": ["Walk past the stories and the pillows."]})
    c = referral.referral_counts(df, nlp)
    assert c.n_objects.iloc[0] >= 1  # pillows -> pillow
