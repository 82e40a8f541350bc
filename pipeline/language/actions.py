"""Action phrases from navigation instructions: the paper's Algorithm 2 on spaCy parses.

Algorithm 2 (appendix "Algorithm to extract action phrases") walks consecutive word pairs
``(w_j, w_j+1)``; ``check_verb`` gives each word a class:

    l_typ = {TRANVERB, DITRANVERB, INTRANVERB, NOUN}
    l_pos = {ADV, ADP, INTJ, DET, INTRANVERB}
    if class(w_j) in l_typ:
        if class(w_j+1) in l_pos: emit "w_j w_j+1"
        elif class(w_j) != NOUN:  emit "w_j"

How spaCy's analysis maps to ``check_verb`` (the paper does not say; this is our reading):

* a token is a *verb* when its coarse ``pos_`` is VERB (AUX such as "be" is not an action),
  after the imperative correction below;
* TRANVERB   - the verb has a direct object: a ``dobj`` child ("exit the bedroom", "take a
  left"); for a token we re-tagged as a verb, a noun child to its right that the parser
  attached as ``npadvmod``/``appos``/``attr`` also counts (that is how the parser misattaches
  the object of a verb it took for a noun);
* DITRANVERB - a direct object and a second complement: a ``dative``/``iobj``/``oprd``
  child, or a ``prep`` child with its own ``pobj`` ("take the stairs to the second floor");
* INTRANVERB - any other verb ("walk past the tv", "turn left", "wait");
* NOUN / ADV / ADP / INTJ / DET - spaCy's ``pos_`` as is (PROPN counts as NOUN).

Imperative correction. en_core_web_sm is trained on news text and tags sentence-initial
imperatives wrongly ("Turn left" -> Turn/NOUN left/VERB(VBD, "leave"), "Exit the room" ->
Exit/NOUN). We therefore parse the text with its tokens lower-cased (which fixes most of
it; the tokenisation stays that of the text as written) and then
re-tag (1) a word of :data:`NAV_VERBS` at the start of a clause (sentence start, or after
punctuation, a conjunction or "then"), or followed by a direction word or an adverb ("at the
bottom turn slightly right"), as VERB, and (2) a direction word of
:data:`DIRECTION_WORDS` tagged VERB/ADJ/NOUN right after a verb or an adverb as ADV.

Extension beyond the algorithm (kind ``"direction"``): a direction word whose syntactic
head is a verb, or a motion preposition (to/towards) attached to a verb ("turn slightly
left", "take a left", "turn to your right"; not "on your right", which places a
landmark), and that is not already the second word of a phrase, is emitted on its own,
because Algorithm 2 drops the direction in "turn slightly left" -> "turn slightly".
Pass ``directions=False`` for the algorithm alone; ``nouns=False`` drops the NOUN-led
pairs ("door on") that the algorithm emits but that are not actions.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from spacy import symbols as S

from pipeline.errors import InputError, require_columns

KINDS = ("tranverb", "ditranverb", "intranverb", "noun", "direction")
# Integer class codes used inside the vectorised pass (index into KINDS for the first 4).
TRAN, DITRAN, INTRAN, NOUN, ADV, ADP, INTJ, DET, OTHER = range(9)
_L_TYP = np.array([TRAN, DITRAN, INTRAN, NOUN])
_L_POS = np.array([ADV, ADP, INTJ, DET, INTRAN])

NAV_VERBS = frozenset(
    """walk go turn stop wait exit enter take leave continue make pass move head keep stand
    follow cross proceed step start climb descend ascend veer travel bear face pause approach
    navigate circle curve rotate pivot halt stay remain reach look come get use hang run jog
    loop swing""".split()
)
DIRECTION_WORDS = frozenset(
    """left right around straight forward forwards ahead back backward backwards up down
    upstairs downstairs""".split()
)
_MOTION_PREPS = ("to", "towards", "toward")
# A word after which a new clause (and so an imperative verb) may start.
_CLAUSE_OPENERS = frozenset("and then now please finally next also but or & so".split())

OUTPUT_COLUMNS = ["instr_id", "sub_idx", "k", "phrase", "kind", "start", "end"]
_ASCII_LETTER = re.compile(r"[A-Za-z]")
_ANY_LETTER = re.compile(r"[^\W\d_]")
_ATTRS = ["LOWER", "POS", "DEP", "HEAD", "SENT_START", "IS_PUNCT", "IS_SPACE", "IS_STOP", "IDX"]


def _hashes(nlp, words) -> np.ndarray:
    return np.array([nlp.vocab.strings.add(w) for w in words], dtype=np.uint64)


def explode_instructions(instructions: pd.DataFrame) -> pd.DataFrame:
    """Rows ``(instr_id, sub_idx, text)`` for :func:`parse_actions` from an instructions table.

    Each instruction gives one row with ``sub_idx = -1`` (the whole text) and, where
    ``sub_instructions`` is a non-empty list, one row per sub-instruction (0-based ``sub_idx``).
    """
    _require(instructions, ["instr_id", "text"], "explode_instructions input")
    whole = pd.DataFrame(
        {"instr_id": instructions["instr_id"].to_numpy(), "sub_idx": -1,
         "text": instructions["text"].to_numpy()}
    )
    if "sub_instructions" not in instructions.columns:
        return whole
    subs = instructions[["instr_id", "sub_instructions"]].reset_index(drop=True).explode(
        "sub_instructions")
    subs = subs[subs["sub_instructions"].notna()]
    subs = subs.assign(sub_idx=subs.groupby(level=0).cumcount()).rename(
        columns={"sub_instructions": "text"})
    return pd.concat([whole, subs[["instr_id", "sub_idx", "text"]]], ignore_index=True)


def lowercase_docs(nlp, texts):
    """Tokenise ``texts`` as written, then lower-case each token (a generator of Docs).

    Lower-casing the raw string would change spaCy's tokenisation: its infix rule splits
    "room.Walk" but not "room.walk", which would also merge two sentences. Building the Doc
    from the original tokens keeps token indices identical to ``nlp(text)``'s.
    """
    from spacy.tokens import Doc

    for d in nlp.tokenizer.pipe(texts, batch_size=1000):
        yield Doc(nlp.vocab, words=[t.lower_ for t in d],
                  spaces=[bool(t.whitespace_) for t in d])


_require = require_columns  # shared check (pipeline.errors)


def _text_or_missing(t) -> bool:
    if isinstance(t, str) or t is None or t is pd.NA:
        return True
    return isinstance(t, float) and np.isnan(t)


def _screen(texts: pd.Series, keys, source: str):
    """Split texts into parseable ones and the empty / non-English ones (by position)."""
    bad_type = ~texts.map(_text_or_missing).to_numpy(dtype=bool)
    if bad_type.any():
        i = int(np.flatnonzero(bad_type)[0])
        raise InputError(source, record=keys[i], field="text", expected="a string",
                         got=type(texts.iloc[i]).__name__)
    s = texts.fillna("").astype(str)
    empty = s.str.strip().eq("").to_numpy()
    # Non-English: no letters, or fewer than half of them ASCII (the parser is English only
    # and returns nonsense tags for e.g. Chinese or Hindi text).
    n_letters = s.str.count(_ANY_LETTER.pattern).to_numpy()
    n_ascii = s.str.count(_ASCII_LETTER.pattern).to_numpy()
    non_english = ~empty & ((n_letters == 0) | (n_ascii * 2 < n_letters))
    return s.to_numpy(dtype=object), empty, non_english


@dataclass
class TokenTable:
    """All tokens of many parsed texts as flat arrays (row = token), plus per-text bookkeeping.

    ``texts`` are all input texts; only ``ok_idx`` of them were parsed (doc ``d`` is input
    text ``ok_idx[d]``). ``head`` is an absolute index into the flat arrays; ``idx`` is the
    character offset of a token in its text; ``pos`` is spaCy's coarse POS after the
    imperative correction and ``cls`` Algorithm 2's word class (see :func:`classify_tokens`).
    """

    texts: np.ndarray
    empty: np.ndarray
    non_english: np.ndarray
    ok_idx: np.ndarray
    lens: np.ndarray
    lower: np.ndarray
    pos: np.ndarray
    dep: np.ndarray
    head: np.ndarray
    sent_start: np.ndarray
    punct: np.ndarray
    space: np.ndarray
    stop: np.ndarray
    idx: np.ndarray
    cls: np.ndarray = field(default=None)

    @property
    def offsets(self) -> np.ndarray:
        return np.cumsum(self.lens) - self.lens

    @property
    def doc_of_tok(self) -> np.ndarray:
        return np.repeat(np.arange(len(self.lens)), self.lens)

    @property
    def first_in_doc(self) -> np.ndarray:
        m = np.zeros(len(self.lower), dtype=bool)
        m[self.offsets[self.lens > 0]] = True
        return m

    @property
    def last_in_doc(self) -> np.ndarray:
        m = np.zeros(len(self.lower), dtype=bool)
        m[(self.offsets + self.lens - 1)[self.lens > 0]] = True
        return m

    def words(self, nlp) -> np.ndarray:
        """Lower-case token strings, looked up once per distinct word."""
        uniq, inv = np.unique(self.lower, return_inverse=True)
        table = np.empty(len(uniq), dtype=object)
        table[:] = [nlp.vocab.strings[int(h)] for h in uniq]
        return table[inv]


def parse_table(texts, nlp, keys=None, source="texts", batch_size=256, n_process=1,
                lowercase=True) -> TokenTable:
    """Screen, parse (``nlp.pipe``) and flatten ``texts`` (a sequence/Series of str).

    ``keys`` (one per text) only name records in errors. Empty and non-English texts are not
    parsed (see :class:`TokenTable`); a text that is neither a string nor missing raises
    :class:`~pipeline.errors.InputError`.
    """
    texts = pd.Series(list(texts) if not isinstance(texts, pd.Series) else texts.to_list(),
                      dtype=object)
    keys = list(range(len(texts))) if keys is None else list(keys)
    raw, empty, non_english = _screen(texts, keys, source)
    ok_idx = np.flatnonzero(~(empty | non_english))
    to_parse = raw[ok_idx].tolist()
    if lowercase:
        to_parse = lowercase_docs(nlp, to_parse)
    docs = nlp.pipe(to_parse, batch_size=batch_size, n_process=n_process)
    return table_from_docs(docs, nlp, raw, empty, non_english, ok_idx)


def table_from_docs(docs, nlp, texts=None, empty=None, non_english=None,
                    ok_idx=None) -> TokenTable:
    """Flatten already parsed Docs (tagger + parser run) into a :class:`TokenTable`.

    Without ``texts`` etc. every doc counts as one parsed text (``doc.text``).
    """
    docs = list(docs)
    if texts is None:
        texts = np.array([d.text for d in docs], dtype=object)
        empty = np.zeros(len(docs), dtype=bool)
        non_english = empty.copy()
        ok_idx = np.arange(len(docs))
    raw = texts
    arrs = [d.to_array(_ATTRS) for d in docs]
    lens = np.fromiter((len(a) for a in arrs), dtype=np.int64, count=len(arrs))
    a = (np.concatenate(arrs, axis=0) if arrs else np.zeros((0, len(_ATTRS)), np.uint64))
    sig = a.view(np.int64)
    n = len(a)
    tt = TokenTable(texts=raw, empty=empty, non_english=non_english, ok_idx=ok_idx, lens=lens,
                    lower=a[:, 0].copy(), pos=sig[:, 1].copy(), dep=sig[:, 2].copy(),
                    head=np.arange(n) + sig[:, 3], sent_start=sig[:, 4].copy(),
                    punct=sig[:, 5].astype(bool), space=sig[:, 6].astype(bool),
                    stop=sig[:, 7].astype(bool), idx=sig[:, 8].copy())
    tt.cls, tt.pos = classify_tokens(nlp, tt.lower, tt.pos, tt.dep, tt.head, tt.first_in_doc,
                                     tt.sent_start, tt.punct)
    return tt


def classify_tokens(nlp, lower, pos, dep, head, first_in_doc, sent_start, punct):
    """Algorithm 2's ``check_verb`` for every token of a flat token array.

    ``head`` holds absolute token indices into the same flat array. Returns
    ``(cls, pos_fixed)``: the class code per token (TRAN/DITRAN/INTRAN/NOUN/ADV/ADP/INTJ/
    DET/OTHER) and the coarse POS after the imperative correction.
    """
    n = len(lower)
    pos = pos.copy()
    prev_lower = np.roll(lower, 1)
    prev_pos = np.roll(pos, 1)
    prev_punct = np.roll(punct, 1).astype(bool)
    openers = _hashes(nlp, _CLAUSE_OPENERS)
    clause_start = (first_in_doc | (sent_start == 1) | prev_punct | (prev_pos == S.CCONJ)
                    | np.isin(prev_lower, openers))
    directional = np.isin(lower, _hashes(nlp, DIRECTION_WORDS))
    nav = np.isin(lower, _hashes(nlp, NAV_VERBS))
    # "At the bottom turn slightly right": a clause after a fronted phrase; a navigation
    # word followed by a direction word or an adverb is a verb wherever it stands.
    next_lower_dir = np.append(directional[1:], False) & ~np.append(first_in_doc[1:], True)
    next_adv = np.append(pos[1:] == S.ADV, False) & ~np.append(first_in_doc[1:], True)
    # ... unless a determiner or a direction shows it is a noun ("a left turn right after").
    modified = np.isin(prev_pos, [S.DET, S.NUM]) | np.roll(directional, 1)
    retagged = (nav & (clause_start | ((next_lower_dir | next_adv) & ~modified))
                & (pos != S.VERB) & (pos != S.AUX))
    pos[retagged] = S.VERB
    # Direction words the tagger read as "left" = past of "leave", ADJ "right", ...
    prev_pos = np.roll(pos, 1)
    after_action = ~first_in_doc & ((prev_pos == S.VERB) | (prev_pos == S.ADV))
    pos[directional & after_action & np.isin(pos, [S.VERB, S.ADJ, S.NOUN])] = S.ADV

    is_verb = pos == S.VERB
    idx = np.arange(n)
    has_child = lambda mask: np.bincount(head[mask & (head != idx)], minlength=n) > 0  # noqa: E731
    dep_id = lambda *names: _hashes(nlp, names)  # noqa: E731
    dobj = has_child(np.isin(dep, dep_id("dobj")))
    # Objects the parser misattached to a verb it thought was a noun.
    noun_like = np.isin(pos, [S.NOUN, S.PROPN, S.PRON])
    misattached = np.zeros(n, dtype=bool)
    cand = noun_like & np.isin(dep, dep_id("npadvmod", "appos", "attr")) & (head < idx)
    misattached[np.unique(head[cand])] = True
    obj = dobj | (misattached & retagged)
    second = has_child(np.isin(dep, dep_id("dative", "iobj", "oprd")))
    # A prep child of the verb that itself governs a pobj: "take the stairs [to the floor]".
    pobj_heads = head[np.isin(dep, dep_id("pobj"))]
    prep_with_obj = np.zeros(n, dtype=bool)
    prep_with_obj[pobj_heads] = True
    second |= has_child(np.isin(dep, dep_id("prep")) & prep_with_obj)

    cls = np.full(n, OTHER, dtype=np.int64)
    cls[np.isin(pos, [S.NOUN, S.PROPN])] = NOUN
    cls[pos == S.ADV] = ADV
    cls[pos == S.ADP] = ADP
    cls[pos == S.INTJ] = INTJ
    cls[pos == S.DET] = DET
    cls[is_verb] = INTRAN
    cls[is_verb & obj] = TRAN
    cls[is_verb & obj & second] = DITRAN
    return cls, pos


def extract_phrases(tt: TokenTable, nlp, nouns: bool = True, directions: bool = True):
    """Algorithm 2 (plus direction words) over a :class:`TokenTable`.

    Returns flat arrays ``(doc, start, end, kind, phrase)`` sorted by doc then start, with
    ``start``/``end`` token indices local to each doc (end exclusive).
    """
    cls, lower, head = tt.cls, tt.lower, tt.head
    n = len(cls)
    # Pairs (w_j, w_j+1) within one text; the last token pairs with "nothing" (not in
    # l_pos), so a final bare verb ("... and stop") still counts as a phrase.
    nxt = np.where(tt.last_in_doc, OTHER, np.append(cls[1:], OTHER)[:n])
    typ = np.isin(cls, _L_TYP)
    pair = typ & np.isin(nxt, _L_POS)
    single = typ & ~pair & (cls != NOUN)
    if not nouns:
        pair &= cls != NOUN
    starts = np.flatnonzero(pair | single)
    ends = starts + np.where(pair[starts], 2, 1)
    kinds = np.asarray(KINDS, dtype=object)[np.minimum(cls[starts], NOUN)]

    if directions:
        second_word = np.zeros(n, dtype=bool)
        second_word[starts[pair[starts]] + 1] = True
        verb_cls = np.isin(cls, [TRAN, DITRAN, INTRAN])
        # Only motion prepositions: "on your left" places a landmark, "to your left" moves.
        head_is_prep_of_verb = (np.isin(lower[head], _hashes(nlp, _MOTION_PREPS))
                                & verb_cls[head[head]])
        direction = (np.isin(lower, _hashes(nlp, DIRECTION_WORDS)) & ~second_word
                     & (head != np.arange(n)) & (verb_cls[head] | head_is_prep_of_verb)
                     & ~verb_cls)
        d_idx = np.flatnonzero(direction)
        starts = np.concatenate([starts, d_idx])
        ends = np.concatenate([ends, d_idx + 1])
        kinds = np.concatenate([kinds, np.full(len(d_idx), "direction", dtype=object)])
        order = np.lexsort((ends, starts))
        starts, ends, kinds = starts[order], ends[order], kinds[order]

    words = tt.words(nlp)
    phrase = words[starts].copy()
    two = ends - starts == 2
    phrase[two] = phrase[two] + " " + words[starts[two] + 1]
    doc = tt.doc_of_tok[starts]
    off = tt.offsets[doc]
    return doc, starts - off, ends - off, kinds, phrase


def parse_actions(texts: pd.DataFrame, nlp, batch_size: int = 256, n_process: int = 1,
                  lowercase: bool = True, nouns: bool = True,
                  directions: bool = True) -> pd.DataFrame:
    """Run Algorithm 2 over many texts; return the ``action_phrases`` table.

    ``texts``: DataFrame with columns ``instr_id``, ``sub_idx`` (-1 = whole instruction,
    else the sub-instruction index) and ``text``; ``(instr_id, sub_idx)`` must be unique
    (:func:`explode_instructions` builds it from an instructions table). ``nlp``: a spaCy
    pipeline with tagger, attribute rules (spaCy's ``attribute_ruler`` or its exact fast
    equivalent) and parser (:func:`pipeline.language.nlp.load_nlp`).
    Texts go through ``nlp.pipe`` in batches of ``batch_size`` (``n_process`` > 1 forks
    spaCy workers).

    Returns one row per phrase with columns ``instr_id, sub_idx, k, phrase, kind, start,
    end``: ``k`` numbers the phrases of one text in order, ``phrase`` is lower-case,
    ``kind`` is one of :data:`KINDS`, ``[start, end)`` is the token span in spaCy's
    tokenisation of the text (``nlp.tokenizer(text)``; ``lowercase`` only lower-cases the
    tokens before tagging, see :func:`lowercase_docs`). ``df.attrs["skipped"]`` counts
    texts that gave no action, by reason: ``empty``, ``non_english`` (neither is parsed),
    ``no_verbs`` (parsed, no verb found: only NOUN pairs can come from it);
    ``df.attrs["skipped_keys"]`` lists their ``(instr_id, sub_idx)`` per reason, and
    ``df.attrs["n_texts"]`` the number of input rows.
    """
    source = (texts.attrs.get("source", "parse_actions input")
              if isinstance(texts, pd.DataFrame) else "parse_actions input")
    _require(texts, ["instr_id", "sub_idx", "text"], source)
    keys = list(zip(texts["instr_id"].tolist(), texts["sub_idx"].tolist()))
    dup = texts.duplicated(["instr_id", "sub_idx"]).to_numpy()
    if dup.any():
        i = int(np.flatnonzero(dup)[0])
        raise InputError(source, record=f"{keys[i][0]}/{keys[i][1]}", field="instr_id, sub_idx",
                         expected="unique (instr_id, sub_idx) pairs")
    tt = parse_table(texts["text"], nlp, keys=[f"{a}/{b}" for a, b in keys], source=source,
                     batch_size=batch_size, n_process=n_process, lowercase=lowercase)
    doc, start, end, kind, phrase = extract_phrases(tt, nlp, nouns=nouns, directions=directions)

    rows = texts.iloc[tt.ok_idx[doc]]
    out = pd.DataFrame({
        "instr_id": rows["instr_id"].to_numpy(),
        "sub_idx": rows["sub_idx"].to_numpy().astype(np.int64),
        "k": pd.Series(doc).groupby(doc).cumcount().to_numpy().astype(np.int64),
        "phrase": phrase.astype(object),
        "kind": kind.astype(object),
        "start": start.astype(np.int64),
        "end": end.astype(np.int64),
    })[OUTPUT_COLUMNS]

    has_verb = np.bincount(tt.doc_of_tok[np.isin(tt.cls, [TRAN, DITRAN, INTRAN])],
                           minlength=len(tt.lens)) > 0
    no_verbs = np.zeros(len(tt.texts), dtype=bool)
    no_verbs[tt.ok_idx[~has_verb]] = True
    reasons = {"empty": tt.empty, "non_english": tt.non_english, "no_verbs": no_verbs}
    out.attrs["skipped"] = {r: int(m.sum()) for r, m in reasons.items()}
    out.attrs["skipped_keys"] = {r: [keys[i] for i in np.flatnonzero(m)]
                                 for r, m in reasons.items()}
    out.attrs["n_texts"] = len(tt.texts)
    return out
