"""FGR2R-style sub-instructions and their viewpoint spans, for splits that have none.

Two parts:

* a **chunker** (:func:`chunk_texts`, :func:`chunk_instruction`) that cuts an instruction
  where FGR2R's annotation tends to: at sentence boundaries (after . ! ? ;); before "and"
  + verb, unless what precedes is a bare turn ("turn right and walk down the hall" stays
  whole) or one word ("stop and wait"); before ", then" + verb; before a verb that follows
  a comma when at least ``min_comma_words`` words precede it, unless they are a bare turn
  or a fronted "after/when/once ..." clause. The rules come from boundary rates read off
  FGR2R val_seen (sentence starts are cut 99 % of the time, "and" + verb after a longer
  clause ~90 %, after a bare turn ~15 %, ", verb" ~50 %); bench/bench_align.py measures
  the chunk-count agreement.
* an **aligner** (:func:`align_chunks`) that gives each chunk a 1-based ``[start, end]``
  viewpoint span, in FGR2R's convention: the first span starts at 1, the last ends at the
  path length, and each span starts where the previous one ends (adjacent spans share a
  viewpoint). It maximises, by dynamic programming over the span boundaries, a sum of
  per-chunk scores (:func:`span_scores`): the span's share of the path (a mix of its share
  of viewpoints and of metres) close to the chunk's expected share (more for longer chunks
  and for "down the hallway" / "straight" ones, little for "wait there"), turn words
  ("turn left", "take a right", "turn around") matched to heading changes at the span's
  viewpoints, stop-only chunks on few edges, stairs words matched to height change, and
  chunk boundaries at viewpoints where the path turns.

Geometry: heading = atan2(dx, dy), clockwise from +y (Matterport convention), so a
right turn increases the heading; the turn at viewpoint j is the heading change of the
edge leaving j relative to the edge arriving at j (for the first viewpoint, relative to
the path's start heading when given, else none).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from pipeline.language.actions import DITRAN, INTRAN, TRAN, TokenTable, parse_table, table_from_docs
from pipeline.errors import InputError, require_columns
from pipeline.language.nlp import r2r_tokenize

# Words that may make up a bare turn ("turn slightly left", "take a sharp right").
TURN_ONLY_WORDS = frozenset(
    """turn turning take make veer bear go head hang swing left right around slightly slight
    sharp hard a an the another to your immediate immediately quick u back then""".split()
)
_DIRS = frozenset({"left", "right", "around"})
SUBORDINATORS = frozenset({"after", "when", "once", "as", "before", "until", "if", "while"})
# Landmark, not turn: "the door on the left", "at your right", "the left side".
_LANDMARK_PREV = frozenset({"on", "at", "in", "by", "of", "from", "the", "your", "its"})
_TURN_PREV = frozenset(
    """turn turning turns take make veer bear go head hang swing slight slightly sharp hard a
    another quick immediate immediately then and u""".split()
)
STOP_WORDS = frozenset({"stop", "wait", "stand", "halt", "pause", "remain", "stay", "end"})
MOVE_WORDS = frozenset(
    """walk go turn enter exit take head continue proceed climb descend ascend pass cross move
    follow leave make veer bear step travel approach circle navigate hang swing""".split()
)
STAIR_WORDS = frozenset(
    {"stairs", "stair", "steps", "staircase", "stairway", "upstairs", "downstairs", "step"})
# "down the hallway", "all the way": chunks that cover more ground than their word count says.
LONG_WORDS = frozenset({"hallway", "hall", "corridor", "straight", "way", "end", "length"})


@dataclass(frozen=True)
class AlignParams:
    """Weights of the span score (see :func:`span_scores`).

    Defaults were picked by random search on the even path ids of FGR2R val_seen and
    checked on the odd ones (bench/bench_align.py prints both halves).
    """

    length: float = 20.0      # penalty per unit |path share - expected share|
    word_power: float = 0.25  # expected share ~ n_words ** word_power
    long_bonus: float = 0.5   # expected share x (1 + long_bonus) for hallway/straight chunks
    stop_share: float = 0.6   # expected share weight of a stop-only chunk
    turn: float = 2.0         # reward for each turn word matched by a heading change
    turn_scale: float = 45.0  # degrees of heading change that count as a full match
    stop_edges: float = 1.0   # penalty per edge covered by a stop-only chunk
    stairs: float = 2.0       # reward x share of height change covered, for stairs chunks
    turn_later: float = 0.5   # weight of a turn matched after the span's first viewpoint
    boundary_turn: float = 0.3  # reward x |heading change|/90 at a chunk's first viewpoint
    # share = (1-edge_mix) * distance share + edge_mix * edge share: FGR2R annotators count
    # viewpoints more than metres (1.0 and 0.75 score the same on held-out paths).
    edge_mix: float = 0.75
    min_comma_words: int = 3  # chunker: words before ", <verb>" needed to cut there


# ----------------------------------------------------------------------------- chunking

def _chunk_starts(tt: TokenTable, words: np.ndarray, min_comma_words: int) -> np.ndarray:
    """Boolean mask over the flat tokens: a chunk starts at this token."""
    n = len(words)
    first, last = tt.first_in_doc, tt.last_in_doc
    verb = np.isin(tt.cls, [TRAN, DITRAN, INTRAN])
    nxt = lambda m, k=1: np.concatenate([m[k:], np.zeros(k, bool)])[:n]  # noqa: E731
    prv = lambda m, k=1: np.concatenate([np.zeros(k, bool), m[:-k] if n else m])[:n]  # noqa: E731
    same_doc_next = ~last
    same_doc_next2 = same_doc_next & nxt(same_doc_next)
    is_and, is_then = words == "and", words == "then"
    comma = np.isin(words, [",", ";", ":"])
    # Sentence starts only after sentence-final punctuation or a line break: the parser also
    # starts sentences at "After walking in | turn left", which FGR2R keeps whole.
    final_punct = np.isin(words, [".", "!", "?", ";"]) | (tt.space & np.array(
        ["\n" in w for w in words], dtype=bool) if n else np.zeros(0, bool))
    # (a space token or a closing quote may stand between: "room.  Walk", 'left." Walk')
    after_final = prv(final_punct) | (prv(tt.space | tt.punct) & prv(final_punct, 2))
    sent = (tt.sent_start == 1) & ~first & after_final
    verb_next = nxt(verb) & same_doc_next
    and_then_verb = nxt(is_then) & nxt(verb, 2) & same_doc_next2
    cand_and = is_and & (verb_next | and_then_verb) & ~first
    cand_then = is_then & prv(comma) & verb_next & ~first
    cand_comma = verb & prv(comma) & ~first
    cand = sent | cand_and | cand_then | cand_comma

    # Stats of the segment that ends just before each candidate (segments cut at every
    # candidate; an approximation of the chunk so far that needs no sequential pass).
    seg = np.cumsum(cand | first) - 1
    wordlike = ~(tt.punct | tt.space)
    n_seg = int(seg[-1]) + 1 if n else 0
    seg_words = np.bincount(seg[wordlike], minlength=n_seg)
    non_turn = wordlike & ~np.isin(words, list(TURN_ONLY_WORDS))
    seg_nonturn = np.bincount(seg[non_turn], minlength=n_seg)
    seg_dir = np.bincount(seg[np.isin(words, list(_DIRS))], minlength=n_seg)
    turn_only = (seg_nonturn == 0) & (seg_dir > 0)
    # "After walking into the room, turn left": the verb after the comma is the main clause
    # of a fronted subordinate one, and FGR2R keeps both in one chunk.
    seg_subord = np.isin(words[np.flatnonzero(cand | first)], list(SUBORDINATORS))
    prev_seg = np.maximum(seg - 1, 0)
    # "Stop and wait there" stays whole: no cut after a one-word segment.
    keep = (sent | (cand_and & ~turn_only[prev_seg] & (seg_words[prev_seg] > 1)) | cand_then
            | (cand_comma & ~turn_only[prev_seg] & ~seg_subord[prev_seg]
               & (seg_words[prev_seg] >= min_comma_words)))
    starts = first | keep

    # No chunk without a word: a punctuation-only chunk joins the one before it; an empty
    # first chunk (a text opening with "- ") takes in the chunk after it.
    cid = np.cumsum(starts) - 1
    n_chunks = int(cid[-1]) + 1 if n else 0
    empty = np.bincount(cid[wordlike], minlength=n_chunks) == 0
    starts &= ~(empty[cid] & ~first)
    cid = np.cumsum(starts) - 1
    doc = tt.doc_of_tok
    first_cid = cid[first]  # per doc
    first_empty = empty[np.cumsum(first | keep)[first] - 1] if n else np.zeros(0, bool)
    starts &= ~((cid == first_cid[doc] + 1) & first_empty[doc] & starts & ~first)
    return starts


def _texts_from_starts(tt: TokenTable, starts: np.ndarray) -> list[list[str]]:
    """Cut each parsed text at its chunk starts; strip spaces and trailing , ; :."""
    out: list[list[str]] = [[] for _ in range(len(tt.texts))]
    doc = tt.doc_of_tok[starts]
    chars = tt.idx[starts]
    bounds = np.flatnonzero(np.diff(doc, prepend=-1, append=len(tt.lens)) != 0)
    for k in range(len(bounds) - 1):
        d = int(doc[bounds[k]])
        text = tt.texts[tt.ok_idx[d]]
        cuts = list(chars[bounds[k]:bounds[k + 1]]) + [len(text)]
        pieces = (text[a:b].strip().rstrip(",;:").strip() for a, b in zip(cuts[:-1], cuts[1:]))
        out[tt.ok_idx[d]] = [p for p in pieces if p]
    return out


def chunk_texts(texts, nlp, batch_size: int = 256, n_process: int = 1,
                min_comma_words: int = AlignParams.min_comma_words) -> list[list[str]]:
    """Chunk many instructions (``nlp.pipe`` batches); one list of sub-instructions per text.

    Chunks are substrings of the text as written (spaces and trailing commas stripped).
    Empty or non-English texts give ``[]``.
    """
    tt = parse_table(texts, nlp, source="chunk_texts input", batch_size=batch_size,
                     n_process=n_process)
    return _texts_from_starts(tt, _chunk_starts(tt, tt.words(nlp), min_comma_words))


def chunk_instruction(doc_or_text, nlp=None,
                      min_comma_words: int = AlignParams.min_comma_words) -> list[str]:
    """Sub-instructions of one instruction, given as text (``nlp`` then needed, or the
    default pipeline is loaded) or as an already parsed spaCy Doc."""
    if isinstance(doc_or_text, str):
        if nlp is None:
            from pipeline.language.nlp import load_nlp

            nlp = load_nlp()
        return chunk_texts([doc_or_text], nlp, min_comma_words=min_comma_words)[0]
    doc = doc_or_text
    nlp = _VocabOnly(doc.vocab) if nlp is None else nlp
    tt = table_from_docs([doc], nlp)
    return _texts_from_starts(tt, _chunk_starts(tt, tt.words(nlp), min_comma_words))[0]


class _VocabOnly:
    """What the token-table code needs of a pipeline when only a Doc was given."""

    def __init__(self, vocab):
        self.vocab = vocab


# ----------------------------------------------------------------------------- geometry

@dataclass
class PathGeometry:
    """Per-path quantities the aligner scores against (L = number of viewpoints).

    ``turn[j]``: signed heading change (degrees, right positive) when leaving viewpoint j
    (0-based; 0 for the last one, and for the first one when no start heading is known);
    ``cum``: cumulative distance (m) at each viewpoint, ``cum[0] = 0``; ``climb[j]``:
    cumulative absolute height change at each viewpoint.
    """

    turn: np.ndarray
    cum: np.ndarray
    climb: np.ndarray

    @property
    def n(self) -> int:
        return len(self.cum)


def path_geometry(positions, heading: float | None = None) -> PathGeometry:
    """Geometry of a path from its viewpoint positions ``(L, 3)`` (x, y, z in metres).

    ``heading``: the agent's start heading in radians (R2R ``heading``), used for the turn
    at the first viewpoint.
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 1 or not np.isfinite(p).all():
        raise InputError("path_geometry input", field="positions",
                         expected="a finite (L, 3) array of viewpoint x, y, z, L >= 1",
                         got=f"shape {p.shape}")
    d = np.diff(p, axis=0)
    L = len(p)
    turn = np.zeros(L)
    if L > 1:
        h = np.degrees(np.arctan2(d[:, 0], d[:, 1]))  # clockwise from +y
        prev = np.concatenate([[np.degrees(heading) if heading is not None else h[0]], h[:-1]])
        turn[:-1] = (h - prev + 180.0) % 360.0 - 180.0
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(d, axis=1))])
    climb = np.concatenate([[0.0], np.cumsum(np.abs(d[:, 2]))])
    return PathGeometry(turn=turn, cum=cum, climb=climb)


# ----------------------------------------------------------------------------- chunk cues

@dataclass
class ChunkCues:
    """Lexical cues of the chunks of one instruction (K chunks, from R2R tokens)."""

    n_words: np.ndarray     # (K,)
    turns: list             # per chunk: list of (sign, relative position 0..1); sign +1
                            # right, -1 left, 0 around
    stop_only: np.ndarray   # (K,) bool: stops/waits, no movement verb
    stairs: np.ndarray      # (K,) bool
    long: np.ndarray        # (K,) bool


def chunk_cues(chunks) -> ChunkCues:
    """Turn, stop, stairs and length cues of each chunk (R2R tokenisation, no parser)."""
    toks = [r2r_tokenize(c) for c in chunks]
    turns = []
    for t in toks:
        found = []
        for i, w in enumerate(t):
            if w not in _DIRS:
                continue
            p1 = t[i - 1] if i >= 1 else ""
            p2 = t[i - 2] if i >= 2 else ""
            if w == "around":
                if p1 in {"turn", "turning", "turns", "u", "spin"}:
                    found.append((0, i / max(len(t) - 1, 1)))
                continue
            # "to the left" / "to your right" turn; "on the left", "the left door" place.
            toward = p2 in {"to", "towards", "toward"} and p1 in {"the", "your"}
            if toward or (p1 in _TURN_PREV or (p1 not in _LANDMARK_PREV and i > 0
                                                and t[i - 1] in MOVE_WORDS)):
                found.append((1 if w == "right" else -1, i / max(len(t) - 1, 1)))
        turns.append(found)
    sets = [set(t) for t in toks]
    stop_only = np.array([bool(s & STOP_WORDS) and not (s & MOVE_WORDS) for s in sets], bool)
    return ChunkCues(
        n_words=np.array([len(t) for t in toks], dtype=np.float64),
        turns=turns,
        stop_only=stop_only,
        stairs=np.array([bool(s & STAIR_WORDS) for s in sets], bool),
        long=np.array([bool(s & LONG_WORDS) for s in sets], bool),
    )


# ----------------------------------------------------------------------------- alignment

def span_scores(cues: ChunkCues, geom: PathGeometry, params: AlignParams = AlignParams()):
    """Score ``S[i, a, b]`` of giving chunk i the 0-based viewpoint span [a, b] (a <= b).

    Sum of: ``-length * |share(a, b) - expected share of chunk i|`` where share mixes the
    span's fraction of edges and of metres (``edge_mix``) and the expected share is
    ``n_words**word_power`` (x(1+long_bonus) for hallway/straight chunks; ``stop_share``
    for stop-only chunks) normalised over the instruction; for each turn word of the chunk
    ``+turn * best match``, a match being the signed heading change / turn_scale clipped
    to [-1, 1] ("around": |change| near 180) at viewpoint a, or ``turn_later`` x the best
    one at a+1..b (-1 when no viewpoint of the span has an outgoing edge);
    ``-stop_edges * (b - a)`` for stop-only chunks; ``+stairs * share of height change``
    in the span for chunks naming stairs (paths with more than 0.5 m of it);
    ``+boundary_turn * min(|turn at a| / 90, 1)`` for every chunk but the first. Entries
    with a > b are -inf.
    """
    K, L = len(cues.n_words), geom.n
    a = np.arange(L)[:, None]
    b = np.arange(L)[None, :]
    valid = a <= b
    total = geom.cum[-1]
    edges = (b - a).astype(np.float64)
    share = (geom.cum[b] - geom.cum[a]) / total if total > 0 else np.zeros((L, L))
    if L > 1:
        share = (1 - params.edge_mix) * share + params.edge_mix * edges / (L - 1)
    w = cues.n_words ** params.word_power * (1.0 + params.long_bonus * cues.long)
    w = np.where(cues.stop_only, params.stop_share, w)
    expected = w / w.sum() if w.sum() > 0 else np.full(K, 1.0 / max(K, 1))
    S = -params.length * np.abs(share[None] - expected[:, None, None])

    # Best turn match within [a, b]: a running max over b of the per-viewpoint match.
    has_edge = np.arange(L) < L - 1
    right = np.clip(geom.turn / params.turn_scale, -1, 1)
    around = np.clip((np.abs(geom.turn) - 90.0) / 90.0 * 2 - 1, -1, 1)
    # FGR2R spans mostly start at the viewpoint where their turn happens, so a match at
    # the span's first viewpoint counts fully and one further in by ``turn_later``.
    later = np.full((L, L), -np.inf)  # later[a, b] = max over a < j <= b, per turn kind
    for i, found in enumerate(cues.turns):
        for sign, _ in found:
            m = around if sign == 0 else sign * right
            m = np.where(has_edge, m, -np.inf)
            later[:] = -np.inf
            for start in range(L - 1):
                later[start, start + 1:] = np.maximum.accumulate(m[start + 1:])
            first_m = np.where(has_edge, m, -1.0)[:, None]
            best = np.maximum(first_m, params.turn_later * np.where(np.isfinite(later), later,
                                                                    -1.0))
            S[i] += params.turn * best
    if K > 1:
        S[1:] += params.boundary_turn * np.minimum(np.abs(geom.turn) / 90.0, 1.0)[None, :, None]
    S[cues.stop_only] -= params.stop_edges * edges[None]
    climb_total = geom.climb[-1]
    if climb_total > 0.5:
        climb_share = (geom.climb[b] - geom.climb[a]) / climb_total
        S[cues.stairs] += params.stairs * climb_share[None]
    return np.where(valid[None], S, -np.inf)


def best_spans(S: np.ndarray) -> list[list[int]]:
    """Monotone covering spans maximising ``sum_i S[i, b_i, b_i+1]`` with b_0 = 0, b_K = L-1.

    Returns 1-based ``[start, end]`` per chunk; adjacent spans share their boundary.
    """
    K, L, _ = S.shape
    V = np.full((K + 1, L), -np.inf)
    arg = np.zeros((K + 1, L), dtype=np.int64)
    V[0, 0] = 0.0
    for i in range(K):
        tot = V[i][:, None] + S[i]            # (a, b)
        arg[i + 1] = np.argmax(tot, axis=0)
        V[i + 1] = tot[arg[i + 1], np.arange(L)]
    bounds = [L - 1]
    for i in range(K, 0, -1):
        bounds.append(int(arg[i, bounds[-1]]))
    bounds = bounds[::-1]
    return [[bounds[i] + 1, bounds[i + 1] + 1] for i in range(K)]


def align_chunks(chunks, path_geometry_or_positions, heading: float | None = None,
                 params: AlignParams = AlignParams()) -> list[list[int]]:
    """1-based ``[start, end]`` viewpoint span for each chunk of one instruction.

    ``path_geometry_or_positions``: a :class:`PathGeometry` or an ``(L, 3)`` array of the
    path's viewpoint positions (``heading``, radians, then sets the start heading). Spans
    are monotone and covering: the first starts at 1, the last ends at L, each starts
    where the previous ends.
    """
    geom = (path_geometry_or_positions if isinstance(path_geometry_or_positions, PathGeometry)
            else path_geometry(path_geometry_or_positions, heading))
    chunks = list(chunks)
    if not chunks:
        return []
    return best_spans(span_scores(chunk_cues(chunks), geom, params))


# ----------------------------------------------------------------------------- tables

def _missing_list(v) -> bool:
    return v is None or (isinstance(v, float) and np.isnan(v)) or len(v) == 0


def path_positions(instructions: pd.DataFrame, paths: pd.DataFrame, viewpoints: pd.DataFrame,
                   source: str = "align_split input"):
    """Viewpoint positions and start heading of each instruction's path.

    Returns ``(positions, heading)``: a list (one ``(L, 3)`` array per instruction row, in
    order) and an array of start headings (radians). Joins ``instructions`` to ``paths`` on
    ``(split, path_id)`` (``path_id`` alone when either lacks ``split``) and path
    viewpoints to ``viewpoints`` on ``(scan, viewpoint)``, all in pandas merges.
    """
    _need(paths, ["path_id", "scan", "path"], "paths")
    _need(viewpoints, ["scan", "viewpoint", "x", "y", "z"], "viewpoints")
    keys = ["split", "path_id"] if ("split" in instructions and "split" in paths) else ["path_id"]
    pk = paths[keys + ["scan", "path"] + (["heading"] if "heading" in paths else [])]
    if pk.duplicated(keys).any():
        dup = pk[pk.duplicated(keys)].iloc[0]
        raise InputError("paths", record=str(dup[keys].tolist()), field=", ".join(keys),
                         expected="one path per key")
    left = instructions[keys].reset_index(drop=True).assign(_row=lambda d: np.arange(len(d)))
    joined = left.merge(pk, on=keys, how="left")
    if joined["scan"].isna().any():
        bad = joined[joined["scan"].isna()].iloc[0]
        raise InputError(source, record=instructions["instr_id"].iloc[int(bad["_row"])]
                         if "instr_id" in instructions else int(bad["_row"]),
                         field="path_id", expected="a path present in the paths table",
                         got=bad["path_id"])
    joined = joined.sort_values("_row")
    steps = joined[["_row", "scan", "path"]].explode("path")
    steps = steps.assign(_step=steps.groupby("_row").cumcount())
    pos = steps.merge(viewpoints[["scan", "viewpoint", "x", "y", "z"]],
                      left_on=["scan", "path"], right_on=["scan", "viewpoint"], how="left")
    if pos["x"].isna().any():
        bad = pos[pos["x"].isna()].iloc[0]
        raise InputError("viewpoints", record=f"{bad['scan']}/{bad['path']}", field="viewpoint",
                         expected="every path viewpoint in the viewpoints table")
    pos = pos.sort_values(["_row", "_step"])
    xyz = pos[["x", "y", "z"]].to_numpy(dtype=np.float64)
    counts = np.bincount(pos["_row"].to_numpy(dtype=np.int64), minlength=len(left))
    positions = np.split(xyz, np.cumsum(counts)[:-1])
    heading = (joined["heading"].to_numpy(dtype=np.float64) if "heading" in joined
               else np.full(len(left), np.nan))
    return positions, heading


_need = require_columns  # shared check (pipeline.errors)


def align_split(instructions_df: pd.DataFrame, paths_df: pd.DataFrame,
                viewpoints_df: pd.DataFrame, nlp, params: AlignParams = AlignParams(),
                batch_size: int = 256, n_process: int = 1) -> pd.DataFrame:
    """Fill ``sub_instructions`` and ``chunk_view`` where an instructions table lacks them.

    Rows with both kept as they are; rows with sub-instructions but no ``chunk_view`` get
    spans for those; rows with neither are chunked (:func:`chunk_texts`, one ``nlp.pipe``
    pass over all of them) and aligned. Rows whose text gives no chunk (empty or
    non-English) keep ``[]`` / None. Returns a copy; ``attrs["align"]`` counts rows
    ``kept``, ``aligned`` (given chunks), ``chunked`` and ``unchunkable``.
    """
    _need(instructions_df, ["path_id", "text"], "instructions")
    out = instructions_df.copy()
    n = len(out)
    subs = (out["sub_instructions"].tolist() if "sub_instructions" in out
            else [None] * n)
    views = out["chunk_view"].tolist() if "chunk_view" in out else [None] * n
    has_sub = np.array([not _missing_list(s) for s in subs], dtype=bool)
    has_view = np.array([not _missing_list(v) for v in views], dtype=bool)
    todo_chunk = np.flatnonzero(~has_sub)
    todo_align = np.flatnonzero(~(has_sub & has_view))
    if len(todo_chunk):
        chunks = chunk_texts(out["text"].iloc[todo_chunk], nlp, batch_size=batch_size,
                             n_process=n_process, min_comma_words=params.min_comma_words)
        for i, c in zip(todo_chunk, chunks):
            subs[i] = c
    positions, heading = path_positions(out.iloc[todo_align], paths_df, viewpoints_df)
    unchunkable = 0
    for i, pos, h in zip(todo_align, positions, heading):
        if _missing_list(subs[i]):
            subs[i], views[i] = [], None
            unchunkable += 1
            continue
        views[i] = align_chunks(list(subs[i]), pos, None if np.isnan(h) else float(h), params)
    out["sub_instructions"] = pd.Series([list(s) if s is not None else [] for s in subs],
                                        index=out.index, dtype=object)
    out["chunk_view"] = pd.Series(views, index=out.index, dtype=object)
    out.attrs["align"] = {"kept": int((has_sub & has_view).sum()),
                          "aligned": int((has_sub & ~has_view).sum()),
                          "chunked": int(len(todo_chunk) - unchunkable),
                          "unchunkable": int(unchunkable)}
    return out


def uniform_spans(n_chunks: int, n_viewpoints: int) -> list[list[int]]:
    """Baseline: boundaries equally spaced in viewpoints (what the aligner must beat)."""
    b = np.round(1 + np.arange(n_chunks + 1) * (n_viewpoints - 1) / max(n_chunks, 1))
    b = b.astype(int)
    return [[int(b[i]), int(b[i + 1])] for i in range(n_chunks)]


def _span_stats(pred, gold):
    """Per sub-instruction: both ends within one viewpoint, exact; interior boundary errors."""
    p = np.array([s for spans in pred for s in spans], dtype=np.int64).reshape(-1, 2)
    g = np.array([s for spans in gold for s in spans], dtype=np.int64).reshape(-1, 2)
    within = (np.abs(p - g) <= 1).all(axis=1)
    exact = (p == g).all(axis=1)
    interior = np.concatenate([np.abs(np.array(a)[:-1, 1] - np.array(b)[:-1, 1])
                               for a, b in zip(pred, gold) if len(a) > 1] or [np.zeros(0)])
    return within, exact, interior


def evaluate_alignment(instructions_df: pd.DataFrame, paths_df: pd.DataFrame,
                       viewpoints_df: pd.DataFrame, nlp, params: AlignParams = AlignParams(),
                       batch_size: int = 256) -> dict:
    """Chunker and aligner against human FGR2R annotation (rows with ``chunk_view``).

    Returns a dict of figures (fractions in 0..1):

    * ``chunk_count_agreement``: our chunk count equals the human one; ``chunk_count_mae``;
    * ``span_acc``: aligning the *human* chunks, fraction of sub-instructions whose span
      matches within one viewpoint at both ends; ``span_exact``: both ends exact;
      ``boundary_mae``: mean |error| of interior boundaries (viewpoints);
    * ``uniform_span_acc`` / ``uniform_span_exact`` / ``uniform_boundary_mae``: the same
      for equally spaced boundaries (a baseline: with 5-7 viewpoint paths the one-viewpoint
      tolerance is loose);
    * ``e2e_span_acc`` / ``e2e_span_exact``: our chunks aligned, on the instructions whose
      chunk count agrees with the human one (``n_e2e`` of them);
    * ``n_instructions``, ``n_sub_instructions``.
    """
    _need(instructions_df, ["path_id", "text", "sub_instructions", "chunk_view"], "instructions")
    has = instructions_df["chunk_view"].map(lambda v: not _missing_list(v)).to_numpy(bool)
    df = instructions_df[has].reset_index(drop=True)
    if not len(df):
        raise InputError("instructions", field="chunk_view",
                         expected="at least one instruction with human chunk_view")
    gold = [[list(map(int, s)) for s in v] for v in df["chunk_view"]]
    human = [list(s) for s in df["sub_instructions"]]
    positions, heading = path_positions(df, paths_df, viewpoints_df, "evaluate_alignment input")
    geoms = [path_geometry(p, None if np.isnan(h) else float(h))
             for p, h in zip(positions, heading)]

    pred = [align_chunks(c, g, params=params) for c, g in zip(human, geoms)]
    within, exact, interior = _span_stats(pred, gold)
    uni = [uniform_spans(len(c), g.n) for c, g in zip(human, geoms)]
    u_within, u_exact, u_interior = _span_stats(uni, gold)

    ours = chunk_texts(df["text"], nlp, batch_size=batch_size,
                       min_comma_words=params.min_comma_words)
    n_ours = np.array([len(c) for c in ours])
    n_human = np.array([len(c) for c in human])
    agree = np.flatnonzero(n_ours == n_human)
    e2e = [align_chunks(ours[i], geoms[i], params=params) for i in agree]
    e_within, e_exact, _ = _span_stats(e2e, [gold[i] for i in agree]) if len(agree) else (
        np.zeros(0), np.zeros(0), None)
    mean = lambda x: float(np.mean(x)) if len(x) else float("nan")  # noqa: E731
    return {
        "n_instructions": int(len(df)),
        "n_sub_instructions": int(n_human.sum()),
        "chunk_count_agreement": mean(n_ours == n_human),
        "chunk_count_mae": mean(np.abs(n_ours - n_human)),
        "mean_chunks_ours": mean(n_ours),
        "mean_chunks_human": mean(n_human),
        "span_acc": mean(within),
        "span_exact": mean(exact),
        "boundary_mae": mean(interior),
        "uniform_span_acc": mean(u_within),
        "uniform_span_exact": mean(u_exact),
        "uniform_boundary_mae": mean(u_interior),
        "n_e2e": int(len(agree)),
        "e2e_span_acc": mean(e_within),
        "e2e_span_exact": mean(e_exact),
    }
