"""The evaluation library against pycocoevalcap itself, hand-computed BLEU, and bad inputs."""
import json
import math
import os
import shutil
import stat
from pathlib import Path

import pandas as pd
import pytest

from pipeline.errors import InputError
from pipeline.evaluation.scoring import (CORENLP_JARS, CORENLP_URL, METRICS, SCORES_COLUMNS, Scorer,
                              ScoringError,
                              hypotheses_from_generations, ptb_tokenize, r2r_join,
                              references_from_instructions, score_corpus, scores_frame)
from pipeline.evaluation.scoring._java import pycocoevalcap_dir

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
HAVE_JAVA = shutil.which("java") is not None
needs_java = pytest.mark.skipif(not HAVE_JAVA, reason="java not on PATH")

# A small corpus with capitals, punctuation and repeated words, so tokenisers matter.
REFS = {
    101: ["Walk past the sofa and stop at the door.", "Go past the couch, then wait by the door!",
          "Walk by the sofa; stop near the doorway."],
    102: ["Turn left at the kitchen and go up the stairs.", "Exit the kitchen to the left, climb the stairs."],
    103: ["Go straight down the hallway and enter the bedroom on the right.",
          "Walk down the hall. Enter the second bedroom on your right.",
          "Head down the hallway, then turn right into the bedroom."],
    104: ["Stop in front of the bathroom sink.", "Wait at the sink in the bathroom.",
          "Don't pass the bathroom's sink-cabinet."],
    105: ["Walk out of the bedroom, turn right, and stop at the top of the stairs.",
          "Leave the bedroom and wait at the top of the stairs."],
}
HYPS = {
    101: "Walk past the sofa and wait at the door.",
    102: "Turn left, go up the stairs, the stairs.",
    103: "Walk down the hallway and turn right into the bedroom.",
    104: "Don't go past the bathroom's sink-cabinet.",
    105: "Exit the bedroom and stop at the stairs.",
}


def _coco_style(texts_by_id):
    """What COCOEvalCap.evaluate hands its tokenizer: coco.imgToAnns-like dicts."""
    return {i: [{"image_id": i, "caption": t} for t in (ts if isinstance(ts, list) else [ts])]
            for i, ts in texts_by_id.items()}


def _snapshot(root: Path):
    return sorted((str(p.relative_to(root)), p.stat().st_size, p.stat().st_mtime_ns)
                  for p in root.rglob("*"))


def _read_only_copy(tmp_path, *subdirs):
    """A chmod -w copy of parts of pycocoevalcap, to run the scorer from (as root the
    bits do not stop writes, hence the snapshot comparison in the tests)."""
    pkg, ro = pycocoevalcap_dir(), tmp_path / "pycocoevalcap"
    for sub in subdirs:
        shutil.copytree(pkg / sub, ro / sub, ignore=shutil.ignore_patterns("__pycache__"))
    for p in [ro, *ro.rglob("*")]:
        p.chmod(p.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
    return ro


def _writable_again(root):
    for p in [root, *root.rglob("*")]:
        p.chmod(p.stat().st_mode | stat.S_IWUSR)


# --- BLEU by hand ------------------------------------------------------------------------

def test_bleu_matches_hand_computation():
    # r2r tokens: h1 = turn left at the door door (6), h2 = walk past sofa (3)
    hyps = {"a": "Turn left at the DOOR, door.", "b": "walk past sofa"}
    refs = {"a": ["Turn left at the stairs.", "go left at the door now"],
            "b": ["Walk past the sofa and stop"]}
    result = score_corpus(hyps, refs, metrics=["BLEU"])
    # clipped n-gram matches / guesses over the corpus:
    p1 = 8 / 9   # 'door' counted once in h1 (max 1 in any ref); all of h2
    p2 = 5 / 7   # h1: turn left, left at, at the, the door (not door door); h2: walk past
    p3 = 3 / 5   # h1: turn left at, left at the, at the door; h2: none
    p4 = 2 / 3   # h1: turn left at the, left at the door; h2 has no 4-gram
    # closest reference lengths: 6 (ties broken shortest) and 6 -> r = 12, c = 9
    bp = math.exp(1 - 12 / 9)
    expected = [bp * p1, bp * (p1 * p2) ** 0.5, bp * (p1 * p2 * p3) ** (1 / 3),
                bp * (p1 * p2 * p3 * p4) ** 0.25]
    got = [result[f"BLEU-{k}"].value for k in range(1, 5)]
    assert got == pytest.approx(expected, rel=1e-7)
    assert result.n == 2 and result.n_refs == 3 and result.tokenizer == "r2r"
    assert all("tokenizer=r2r" in result[f"BLEU-{k}"].note for k in range(1, 5))
    assert list(result) == ["BLEU-1", "BLEU-2", "BLEU-3", "BLEU-4"]  # only what was asked


def test_r2r_tokenisation_lowercases_and_drops_punctuation():
    assert r2r_join(["Turn LEFT, then stop.", "don't  go"]) == ["turn left then stop", "don t go"]


# --- equality with pycocoevalcap's own pipeline -------------------------------------------

@needs_java
def test_ptb_python_metrics_equal_cocoevalcap(tmp_path):
    pkg = pycocoevalcap_dir()
    if not os.access(pkg / "tokenizer", os.W_OK):
        pytest.skip("pycocoevalcap's PTBTokenizer (the reference) needs a writable package dir")
    from pycocoevalcap.bleu.bleu import Bleu
    from pycocoevalcap.cider.cider import Cider
    from pycocoevalcap.rouge.rouge import Rouge
    from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

    # The reference: COCOEvalCap.evaluate's tokenisation and scorer calls, minus METEOR/SPICE.
    gts = PTBTokenizer().tokenize(_coco_style(REFS))
    res = PTBTokenizer().tokenize(_coco_style(HYPS))
    bleu, _ = Bleu(4).compute_score(gts, res, verbose=0)
    rouge, _ = Rouge().compute_score(gts, res)
    cider, _ = Cider().compute_score(gts, res)

    ro = _read_only_copy(tmp_path, "tokenizer")
    before = _snapshot(ro)
    try:
        result = score_corpus(HYPS, REFS, metrics=["BLEU", "ROUGE-L", "CIDEr"], tokenizer="ptb",
                              resources_dir=ro)
    finally:
        _writable_again(ro)
    assert _snapshot(ro) == before  # the PTB input file went to a private folder
    for k in range(4):
        assert result[f"BLEU-{k + 1}"].value == pytest.approx(bleu[k], rel=1e-12)
    assert result["ROUGE-L"].value == pytest.approx(rouge, rel=1e-12)
    assert result["CIDEr"].value == pytest.approx(cider, rel=1e-12)
    assert "tokenizer=ptb" in result["CIDEr"].note
    # Our tokenizer client returns exactly pycocoevalcap's strings, including an all-punct line.
    texts = REFS[101] + [HYPS[102], "...", ""]
    ours = ptb_tokenize(texts, workdir=tmp_path)
    theirs = PTBTokenizer().tokenize({0: [{"caption": t} for t in texts]})[0]
    assert ours == theirs
    # The two tokenisers really differ on this corpus (otherwise the option would be moot).
    r2r = score_corpus(HYPS, REFS, metrics=["CIDEr"])
    assert r2r["CIDEr"].value != pytest.approx(cider, rel=1e-6)


@needs_java
def test_meteor_equals_fresh_meteor_reuses_process_and_reads_only(tmp_path):
    from pycocoevalcap.meteor.meteor import Meteor

    fresh = Meteor()  # starts loading now, in parallel with ours
    ro = _read_only_copy(tmp_path, "meteor")
    before = _snapshot(ro)
    second_hyps = {101: "Go past the couch and wait.", 104: "Wait at the bathroom sink."}
    second_refs = {k: REFS[k] for k in second_hyps}
    try:
        with Scorer(["METEOR"], resources_dir=ro) as scorer:
            first = scorer.score(HYPS, REFS)
            pid = scorer._meteor._proc.pid
            second = scorer.score(second_hyps, second_refs)
            assert scorer._meteor._proc.pid == pid and scorer._meteor.alive  # one process
            again = scorer.score(HYPS, REFS)
            proc = scorer._meteor._proc
        assert proc.poll() is not None  # closed with the context
        with pytest.raises(ScoringError, match="closed"):
            scorer.score(HYPS, REFS)
        # The reference: pycocoevalcap's Meteor on the same (r2r-tokenised) strings.
        want = [fresh.compute_score({k: r2r_join(r[k]) for k in h},
                                    {k: r2r_join([h[k]]) for k in h})[0]
                for h, r in ((HYPS, REFS), (second_hyps, second_refs))]
    finally:
        _writable_again(ro)
    assert first["METEOR"].value == pytest.approx(want[0], abs=1e-12)
    assert second["METEOR"].value == pytest.approx(want[1], abs=1e-12)
    assert again["METEOR"].value == first["METEOR"].value
    assert 0 < first["METEOR"].value < 1 and first["METEOR"].value != second["METEOR"].value
    assert _snapshot(ro) == before  # nothing written into the package folder


# --- SPICE when CoreNLP is missing --------------------------------------------------------

def test_spice_missing_is_none_with_actionable_note(tmp_path, monkeypatch):
    fake_pkg = tmp_path / "pkg"            # stands in for pycocoevalcap: no spice/lib jars
    mine, env = tmp_path / "corenlp", tmp_path / "env"
    mine.mkdir(), env.mkdir()
    monkeypatch.setenv("SAS_CORENLP_DIR", str(env))
    with Scorer(["SPICE", "BLEU-4"], corenlp_dir=mine, resources_dir=fake_pkg) as scorer:
        result = scorer.score(HYPS, REFS)
        value, note = result["SPICE"]
        assert value is None
        for piece in (*CORENLP_JARS, str(mine), str(env), str(fake_pkg / "spice" / "lib"),
                      CORENLP_URL, "get_stanford_models"):
            assert piece in note
        assert result["BLEU-4"].value > 0  # the other metrics are unaffected
        assert scorer.spice_status() == (False, note.split("; ", 2)[-1])
        # One jar present: the note names only the other one.
        (mine / CORENLP_JARS[0]).write_bytes(b"")
        note = scorer.score(HYPS, REFS)["SPICE"].note
        assert f"missing {CORENLP_JARS[1]} " in note and f"missing {CORENLP_JARS[0]}" not in note
    frame = scores_frame([("sas", "val_seen", result)])
    assert list(frame.columns) == list(SCORES_COLUMNS)
    spice = frame.set_index("metric").loc["SPICE"]
    assert math.isnan(spice["value"]) and spice["n"] == len(HYPS) and "CoreNLP" in spice["note"]


# --- bad input ----------------------------------------------------------------------------

def test_generation_without_references_is_an_error():
    with pytest.raises(InputError, match=r"gen\.parquet: record 999: field 'path_id'"):
        score_corpus({**HYPS, 999: "walk"}, REFS, metrics=["BLEU"], hyps_source="gen.parquet")


def test_duplicate_path_ids_are_an_error():
    pairs = list(HYPS.items()) + [(102, "another one")]
    with pytest.raises(InputError, match="record 102.*given twice"):
        score_corpus(pairs, REFS, metrics=["BLEU"])
    # 102 and "102" are the same path once ids are normalised (Parquet int vs JSON str).
    with pytest.raises(InputError, match="given twice"):
        score_corpus({**HYPS, "102": "x"}, REFS, metrics=["BLEU"])
    gens = pd.DataFrame({"model": "m", "split": "s", "path_id": [1, 2, 2],
                         "decoding": ["greedy", "greedy", "beam"], "text": ["a", "b", "c"]})
    with pytest.raises(InputError, match="record 2.*filter by decoding"):
        hypotheses_from_generations(gens, "m", "s")
    assert hypotheses_from_generations(gens, "m", "s", decoding="greedy") == {1: "a", 2: "b"}


def test_missing_generations_error_unless_allowed():
    partial = {k: HYPS[k] for k in (101, 102, 103)}
    with pytest.raises(InputError, match="2 have none.*allow_missing"):
        score_corpus(partial, REFS, metrics=["BLEU"])
    result = score_corpus(partial, REFS, metrics=["BLEU"], allow_missing=True)
    assert result.n == 3 and "2 of 5 reference paths had no generation" in result["BLEU-4"].note
    full = score_corpus(partial, {k: REFS[k] for k in partial}, metrics=["BLEU"])
    assert result["BLEU-4"].value == full["BLEU-4"].value


def test_empty_generation_is_scored_and_counted():
    hyps = {**HYPS, 104: "", 105: " ... "}
    result = score_corpus(hyps, REFS, metrics=["BLEU", "ROUGE-L", "CIDEr"])
    assert result.n == 5 and "2 empty generations scored as empty" in result["CIDEr"].note
    fine = score_corpus(HYPS, REFS, metrics=["BLEU", "ROUGE-L", "CIDEr"])
    assert 0 < result["ROUGE-L"].value < fine["ROUGE-L"].value
    assert 0 <= result["CIDEr"].value < fine["CIDEr"].value


@pytest.mark.parametrize("refs, field", [
    ({**REFS, 103: []}, "references"),
    ({**REFS, 103: "one string"}, "references"),
    ({**REFS, 103: ["ok", "  "]}, r"references\[1\]"),
    ({**REFS, 103: ["ok", None]}, r"references\[1\]"),
])
def test_bad_references_are_errors(refs, field):
    with pytest.raises(InputError, match=rf"refs\.parquet: record 103: field '{field}'"):
        score_corpus(HYPS, refs, metrics=["BLEU"], refs_source="refs.parquet")


def test_bad_arguments():
    with pytest.raises(InputError, match="string"):
        score_corpus({**HYPS, 101: None}, REFS, metrics=["BLEU"])
    with pytest.raises(InputError, match="at least one generation"):
        score_corpus({}, REFS, metrics=["BLEU"], allow_missing=True)
    with pytest.raises(ValueError, match="unknown metric"):
        Scorer(["BLEU-5"])
    with pytest.raises(ValueError, match="tokenizer"):
        Scorer(["BLEU"], tokenizer="spacy")
    assert set(METRICS) == {"BLEU-1", "BLEU-2", "BLEU-3", "BLEU-4", "METEOR", "ROUGE-L",
                            "CIDEr", "SPICE"}


# --- real R2R -----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def val_unseen():
    path = DATA / "R2R" / "R2R_val_unseen.json"
    if not path.exists():
        pytest.skip(f"{path} absent")
    return json.loads(path.read_text())


def test_real_split_tables_and_self_reference(val_unseen):
    instructions = pd.DataFrame(
        [{"split": "val_unseen", "path_id": p["path_id"], "instr_id": f"{p['path_id']}_{k}",
          "text": t} for p in val_unseen for k, t in enumerate(p["instructions"])])
    refs = references_from_instructions(instructions, "val_unseen")
    assert len(refs) == 783 and sum(map(len, refs.values())) == 2349
    # A generation equal to one of its own references: BLEU and ROUGE-L are exactly 1.
    hyps = {pid: rs[0] for pid, rs in refs.items()}
    result = score_corpus(hyps, refs, metrics=["BLEU-4", "ROUGE-L"])
    assert result["BLEU-4"].value == pytest.approx(1.0, abs=1e-9)
    assert result["ROUGE-L"].value == pytest.approx(1.0, abs=1e-12)
    # Another path's instruction scores far lower.
    ids = list(refs)
    shifted = {pid: refs[ids[(i + 1) % len(ids)]][0] for i, pid in enumerate(ids)}
    assert score_corpus(shifted, refs, metrics=["BLEU-4"])["BLEU-4"].value < 0.2


def test_fast_rouge_equals_pycocoevalcap_on_real_r2r(val_unseen):
    """pipeline.evaluation.scoring.rouge: pycocoevalcap's ROUGE-L, value for value, on 783 real paths."""
    from pycocoevalcap.rouge.rouge import Rouge

    from pipeline.language.nlp import r2r_tokenize
    from pipeline.evaluation.scoring.rouge import rouge_l

    tok = lambda t: " ".join(r2r_tokenize(t))  # noqa: E731
    gts = {p["path_id"]: [tok(t) for t in p["instructions"][1:]] for p in val_unseen}
    # hypotheses: another path's instruction (partial overlaps), and a few edge cases
    ids = list(gts)
    res = {pid: [tok(val_unseen[(i + 7) % len(ids)]["instructions"][0])] for i, pid in enumerate(ids)}
    res[ids[0]] = [""]                       # empty hypothesis: one empty token in pycocoevalcap
    res[ids[1]] = ["zzz qqq"]                # nothing in common: 0
    res[ids[2]] = [gts[ids[2]][0]]           # a reference itself: 1
    mean, per = rouge_l(gts, res)
    ref_mean, ref_per = Rouge().compute_score(gts, res)
    assert per.tolist() == ref_per.tolist()  # bit-identical
    assert mean == ref_mean
    assert per[1] == 0.0 and per[2] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="same ids"):
        rouge_l(gts, {ids[0]: res[ids[0]]})


def test_cached_cider_equals_pycocoevalcap_on_real_r2r(val_unseen):
    """pipeline.evaluation.scoring.cider: pycocoevalcap's CIDEr bit for bit, also when the cached
    reference side is reused for other hypotheses, and refreshed for other references."""
    from pycocoevalcap.cider.cider import Cider as Reference

    from pipeline.language.nlp import r2r_tokenize
    from pipeline.evaluation.scoring.cider import Cider

    tok = lambda t: " ".join(r2r_tokenize(t))  # noqa: E731
    gts = {p["path_id"]: [tok(t) for t in p["instructions"][1:]] for p in val_unseen}
    ids = list(gts)
    ours = Cider(cache_size=1)
    for shift in (7, 11):  # the second call reuses the references' vectors
        res = {pid: [tok(val_unseen[(i + shift) % len(ids)]["instructions"][0])] for i, pid in enumerate(ids)}
        res[ids[0]], res[ids[1]], res[ids[2]] = [""], ["zzz qqq"], [gts[ids[2]][0]]
        mean, per = ours.compute_score(gts, res)
        ref_mean, ref_per = Reference().compute_score(gts, res)
        assert per.tolist() == ref_per.tolist() and mean == ref_mean
    assert len(ours.cache) == 1
    fewer = {pid: gts[pid][:1] for pid in ids[:200]}  # other references: other document frequencies
    res = {pid: [gts[pid][-1]] for pid in fewer}
    assert ours.compute_score(fewer, res)[1].tolist() == Reference().compute_score(fewer, res)[1].tolist()
    with pytest.raises(ValueError, match="different paths"):
        ours.compute_score(gts, {ids[0]: [""]})


def test_cached_bleu_equals_pycocoevalcap_on_real_r2r(val_unseen):
    """pipeline.evaluation.scoring.bleu: pycocoevalcap's Bleu(4), corpus and per-path values, when
    the cooked references are reused and when the references change."""
    from pycocoevalcap.bleu.bleu import Bleu as Reference

    from pipeline.language.nlp import r2r_tokenize
    from pipeline.evaluation.scoring.bleu import Bleu

    tok = lambda t: " ".join(r2r_tokenize(t))  # noqa: E731
    gts = {p["path_id"]: [tok(t) for t in p["instructions"][1:]] for p in val_unseen}
    ids = list(gts)
    ours = Bleu(cache_size=1)
    for shift in (7, 11):
        res = {pid: [tok(val_unseen[(i + shift) % len(ids)]["instructions"][0])] for i, pid in enumerate(ids)}
        res[ids[0]], res[ids[1]] = [""], [gts[ids[1]][0]]
        assert ours.compute_score(gts, res) == Reference(4).compute_score(gts, res, verbose=0)
    fewer = {pid: gts[pid][:1] for pid in ids[:200]}
    res = {pid: [gts[pid][-1]] for pid in fewer}
    assert ours.compute_score(fewer, res) == Reference(4).compute_score(fewer, res, verbose=0)
    assert len(ours.cache) == 1
    with pytest.raises(ValueError, match="different paths"):
        ours.compute_score(gts, {ids[0]: [""]})


def test_diversity_hand_counted():
    from pipeline.evaluation.scoring.diversity import diversity

    d = diversity(["Turn left, turn left.", "Turn left, turn left.", "Stop."])
    # tokens: [turn left turn left] x2, [stop] -> 9 tokens, 3 distinct words; bigrams: 3+3+0, distinct
    # (turn left) (left turn) -> 2 of 6; texts: 2 distinct of 3
    # 4-grams: one per "turn left turn left", none repeated; "stop" has none and is not averaged
    assert d == {"mean_length": 3.0, "distinct-1": 3 / 9, "distinct-2": 2 / 6, "unique_instructions": 2 / 3,
                 "rep-4": 0.0}
    # "turn left and go turn left and go": 5 4-grams, (turn left and go) twice -> 1 - 4/5; the
    # other text 0 -> mean 0.1
    r = diversity(["Turn left and go, turn left and go.", "Walk past the sofa and stop."])["rep-4"]
    assert r == pytest.approx(0.1)


def test_paired_bootstrap_full_sample_equals_corpus_scores(val_unseen):
    """bootstrap.py: the full-sample values are pycocoevalcap's corpus scores; identical systems
    differ by exactly 0; a real instruction beats another path's instruction everywhere."""
    from pipeline.evaluation.scoring.bootstrap import bleu_from_statistics, bleu_statistics

    sub = val_unseen[:60]
    refs = {p["path_id"]: p["instructions"][1:] for p in sub}
    own = {p["path_id"]: p["instructions"][0] for p in sub}
    other = {p["path_id"]: sub[(i + 5) % len(sub)]["instructions"][0] for i, p in enumerate(sub)}
    with Scorer(metrics=["BLEU-4", "METEOR", "ROUGE-L", "CIDEr"]) as sc:
        cmp = sc.compare(other, own, refs, n_boot=200, seed=1).set_index("metric")
        s_own, s_other = sc.score(own, refs), sc.score(other, refs)
        same = sc.compare(own, own, refs, n_boot=50).set_index("metric")
        with pytest.raises(InputError, match="every path"):
            sc.compare(own, {k: v for k, v in list(own.items())[:10]}, refs)
    for m in ("BLEU-4", "METEOR", "ROUGE-L", "CIDEr"):
        assert cmp.loc[m, "b"] == pytest.approx(s_own[m].value, abs=1e-9), m
        assert cmp.loc[m, "a"] == pytest.approx(s_other[m].value, abs=1e-9), m
        assert cmp.loc[m, "delta"] > 0 and cmp.loc[m, "lo"] > 0 and cmp.loc[m, "p_not_better"] == 0.0, m
        assert cmp.loc[m, "lo"] <= cmp.loc[m, "delta"] <= cmp.loc[m, "hi"], m
        assert same.loc[m, "delta"] == same.loc[m, "lo"] == same.loc[m, "hi"] == 0.0, m
        assert same.loc[m, "p_not_better"] == 1.0, m
    # BLEU statistics by hand: 2 of 3 unigrams, 1 of 2 bigrams, closest reference length 4
    st = bleu_statistics(["a b c"], [["a b x y", "q"]])
    assert st[0].tolist() == [2, 1, 0, 0, 3, 2, 1, 0, 3, 4]
    assert bleu_from_statistics(st.sum(0)) < 1e-3  # no 3-gram / 4-gram match
