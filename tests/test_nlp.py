"""FastAttributeRuler (pipeline/language/nlp.py) against spaCy's own attribute_ruler.

The reference is spaCy's component on the same Docs: real R2R instructions through the
project pipeline, and hand-built Docs for rule semantics the R2R text rarely exercises
(precedence, multi-token rules, negative index, REGEX, comparisons, missing annotation).
"""
import json
import warnings
from pathlib import Path

import pandas as pd
import pytest
import spacy
from spacy.tokens import Doc

from pipeline.language.actions import lowercase_docs, parse_actions
from pipeline.language.nlp import (FAST_RULER, FastAttributeRuler, UnsupportedPattern, load_nlp,
                          use_fast_ruler)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
VAL = DATA / "R2R" / "R2R_val_unseen.json"
N_REAL = 1000


def attrs_of(doc):
    return [(t.i, t.text, t.pos_, t.tag_, t.dep_, str(t.morph), t.lemma_) for t in doc]


@pytest.fixture(scope="module")
def fast():
    return load_nlp()


@pytest.fixture(scope="module")
def slow():
    return load_nlp(fast_ruler=False)


@pytest.fixture(scope="module")
def val_texts():
    if not VAL.exists():
        pytest.skip("no shared data")
    items = json.loads(VAL.read_text())
    texts = [t for it in items for t in it["instructions"]][:N_REAL]
    assert len(texts) == N_REAL
    return texts


def test_load_nlp_swaps_the_ruler_and_keeps_a_switch(fast, slow):
    assert FAST_RULER in fast.pipe_names and "attribute_ruler" not in fast.pipe_names
    assert "attribute_ruler" in slow.pipe_names and FAST_RULER not in slow.pipe_names
    assert fast.pipe_names.index(FAST_RULER) == slow.pipe_names.index("attribute_ruler")
    ruler = fast.get_pipe(FAST_RULER)
    assert ruler.patterns == slow.get_pipe("attribute_ruler").patterns
    assert ruler.skipped == []  # every rule of the model is reproduced


def test_same_attributes_as_spacy_on_real_instructions(fast, slow, val_texts):
    # Tagger and parser once (ruler off), then each ruler on its own copy of every Doc:
    # a difference can only come from the rules. Lower-cased tokens as parse_actions
    # tags them, and the raw text as the path-mixing POS filter does (parser off there:
    # the rules then see no DEP).
    spacy_ruler = slow.get_pipe("attribute_ruler")
    fast_ruler = FastAttributeRuler(slow.vocab)  # a component serves its own pipeline's vocab
    fast_ruler.add_patterns(spacy_ruler.patterns)
    for texts, off in ((list(lowercase_docs(slow, val_texts)), ["attribute_ruler"]),
                       (val_texts[:300], ["attribute_ruler", "parser"])):
        pos = set()
        for doc in slow.pipe(texts, disable=off):
            ref = spacy_ruler(doc.copy())
            assert attrs_of(fast_ruler(doc)) == attrs_of(ref), doc.text
            pos.update(t.pos_ for t in ref)
        assert {"VERB", "NOUN", "ADP", "ADV", "DET", "PUNCT", "PRON"} <= pos


def test_parse_actions_table_unchanged_on_real_instructions(fast, slow, val_texts):
    df = pd.DataFrame({"instr_id": [f"i{k}" for k in range(len(val_texts))], "sub_idx": -1,
                       "text": val_texts})
    got, ref = parse_actions(df, fast), parse_actions(df, slow)
    assert len(ref) > 2 * len(df)
    pd.testing.assert_frame_equal(got, ref)
    assert got.attrs == ref.attrs


# ------------------------------------------------------------- rule semantics, by hand

RULES = [
    {"patterns": [[{"TAG": "NN"}]], "attrs": {"POS": "NOUN", "MORPH": "Number=Sing"}},
    {"patterns": [[{"TAG": "VB"}]], "attrs": {"POS": "VERB"}},
    # later rules win, per attribute: POS overridden, MORPH kept from the rule above
    {"patterns": [[{"TAG": "NN", "LOWER": {"IN": ["left", "right"]}}]], "attrs": {"POS": "ADV"}},
    {"patterns": [[{"LOWER": {"REGEX": "^st.p$"}, "TAG": {"NOT_IN": ["NN", ""]}}]],
     "attrs": {"LEMMA": "stop", "MORPH": "VerbForm=Inf|Mood=Imp"}},  # unsorted morph
    # rules see the Doc as it came: "staircase" still matches TAG NN after this one
    {"patterns": [[{"LENGTH": {">=": 7}, "DEP": "pobj"}]], "attrs": {"TAG": "NNS"}},
    {"patterns": [[{"IS_SPACE": True}]], "attrs": {"POS": "SPACE", "DEP": "dep"}},
    {"patterns": [[{"TAG": "DT"}]], "attrs": {"POS": "DET"}},
    # multi-token rules: overlapping matches, negative index, alternatives of one rule,
    # overriding earlier single-token rules and overridden by later ones
    {"patterns": [[{"LOWER": "go"}, {"LOWER": "go"}]], "attrs": {"POS": "INTJ"}, "index": -1},
    {"patterns": [[{"DEP": "expl"}, {"LOWER": "is"}], [{"LOWER": "turn"}, {}]],
     "attrs": {"POS": "AUX"}, "index": 1},
    {"patterns": [[{"LOWER": "the"}, {"TAG": "NN"}, {"LOWER": "go"}]], "attrs": {"POS": "X"}},
    {"patterns": [[{"LOWER": "right"}]], "attrs": {"POS": "PROPN"}},
]

WORDS = ["there", "is", "the", "left", "go", "go", "go", " ", "stop", "step", "turn", "right",
         "staircase", "stop", "the", "door", "go"]
TAGS = ["EX", "VBZ", "DT", "NN", "VB", "VB", "VB", "_SP", "VB", "NN", "VB", "NN", "NN", "NN",
        "DT", "NN", "VB"]
DEPS = ["expl", "ROOT", "det", "pobj", "conj", "conj", "conj", "punct", "conj", "dobj", "conj",
        "advmod", "pobj", "dobj", "det", "pobj", "conj"]


def hand_docs(vocab):
    kw = dict(words=WORDS, tags=TAGS, deps=DEPS, heads=[1] * len(WORDS))
    yield Doc(vocab, **kw)
    yield Doc(vocab, words=WORDS, tags=TAGS)  # not parsed: DEP missing
    yield Doc(vocab, words=WORDS[:1], tags=TAGS[:1])
    yield Doc(vocab, words=[])


def test_rule_semantics_match_spacy_on_hand_built_docs():
    nlp = spacy.blank("en")
    ref = nlp.add_pipe("attribute_ruler")
    ref.add_patterns(RULES)
    fast = FastAttributeRuler(nlp.vocab)
    fast.add_patterns(RULES)
    for a, b in zip(hand_docs(nlp.vocab), hand_docs(nlp.vocab)):
        assert attrs_of(fast(a)) == attrs_of(ref(b))
    doc = fast(next(hand_docs(nlp.vocab)))
    assert [t.pos_ for t in doc][:7] == ["", "AUX", "X", "ADV", "VERB", "INTJ", "INTJ"]
    assert [doc[11].pos_, doc[12].pos_, doc[12].tag_, doc[14].pos_] == ["PROPN", "NOUN", "NNS", "X"]
    assert (doc[7].pos_, doc[7].dep_) == ("SPACE", "dep")
    assert str(doc[3].morph) == "Number=Sing" and str(doc[8].morph) == "Mood=Imp|VerbForm=Inf"
    assert doc[8].lemma_ == "stop" and doc[13].lemma_ == ""


def test_attrs_limits_what_is_written():
    nlp = spacy.blank("en")
    only_pos = FastAttributeRuler(nlp.vocab, attrs=["POS"])
    only_pos.add_patterns(RULES + [{"patterns": [[{"LOWER": "a", "OP": "+"}]],
                                    "attrs": {"LEMMA": "a"}}])
    assert only_pos.skipped == [3, 4, 11]  # LEMMA/MORPH/TAG only: not compiled, OP or not
    doc = only_pos(next(hand_docs(nlp.vocab)))
    assert doc[3].pos_ == "ADV" and str(doc[3].morph) == "" and doc[12].tag_ == "NN"
    assert (doc[7].pos_, doc[7].dep_) == ("SPACE", "punct")
    with pytest.raises(ValueError, match="NORM"):
        FastAttributeRuler(nlp.vocab, attrs=["NORM"])


@pytest.mark.parametrize("rule", [
    {"patterns": [[{"TAG": "NN", "OP": "+"}]], "attrs": {"POS": "NOUN"}},
    {"patterns": [[{"_": {"foo": True}}]], "attrs": {"POS": "NOUN"}},
    {"patterns": [[{"LOWER": {"FUZZY": "stop"}}]], "attrs": {"POS": "VERB"}},
    {"patterns": [[{"TAG": "NN"}]], "attrs": {"NORM": "noun"}},
])
def test_unsupported_rule_keeps_spacys_ruler(rule):
    nlp = spacy.blank("en")
    nlp.add_pipe("attribute_ruler").add_patterns(RULES[:2] + [rule])
    with pytest.raises(UnsupportedPattern, match="rule 2"):
        FastAttributeRuler(nlp.vocab).add_patterns(RULES[:2] + [rule])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert use_fast_ruler(nlp) is False
    assert "attribute_ruler" in nlp.pipe_names and FAST_RULER not in nlp.pipe_names
    assert any("keeping spaCy's attribute_ruler" in str(w.message) for w in caught)


def test_serialisation_round_trip(tmp_path):
    nlp = spacy.blank("en")
    nlp.add_pipe("attribute_ruler").add_patterns(RULES)
    assert use_fast_ruler(nlp) is True
    nlp.to_disk(tmp_path / "p")
    again = spacy.load(tmp_path / "p")
    assert again.pipe_names == [FAST_RULER]
    assert again.get_pipe(FAST_RULER).patterns == nlp.get_pipe(FAST_RULER).patterns
    words = dict(words=WORDS, tags=TAGS, deps=DEPS, heads=[1] * len(WORDS))
    assert attrs_of(again(Doc(again.vocab, **words))) == attrs_of(nlp(Doc(nlp.vocab, **words)))
    other = FastAttributeRuler(nlp.vocab).from_bytes(nlp.get_pipe(FAST_RULER).to_bytes())
    assert other.patterns == nlp.get_pipe(FAST_RULER).patterns
    assert [p["attrs"] for p in other.patterns] == [r["attrs"] for r in RULES]


@pytest.mark.parametrize("rules", [
    [{"patterns": [[{}]], "attrs": {"POS": "X"}},  # tests no attribute at all
     {"patterns": [[{}, {}]], "attrs": {"POS": "NOUN"}, "index": 1}],
    [{"patterns": [[{"TAG": "NN"}]], "attrs": {"TAG": "NNS"}}],  # reads and writes one column
    [],
])
@pytest.mark.filterwarnings("ignore:.*W036")  # spaCy: "matcher has no patterns"
def test_degenerate_rule_sets_match_spacy(rules):
    nlp = spacy.blank("en")
    ref = nlp.add_pipe("attribute_ruler")
    ref.add_patterns(rules)
    fast = FastAttributeRuler(nlp.vocab)
    fast.add_patterns(rules)
    for a, b in zip(hand_docs(nlp.vocab), hand_docs(nlp.vocab)):
        assert attrs_of(fast(a)) == attrs_of(ref(b))
