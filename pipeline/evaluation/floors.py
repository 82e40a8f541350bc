"""Non-learnt "floor" speakers: what a trained speaker has to beat.

Two baselines that read nothing but the training instructions and the path geometry:

* **constant** — one train instruction for every path: the train instruction whose R2R
  tokens are most similar, on average, to a seeded sample of *other* train instructions (the
  "medoid"). Similarity = mean of unigram-type F1 and bigram-type F1 (sets of distinct
  uni-/bigrams, not clipped counts: a set overlap is a sparse matrix product, so all 14k R2R
  train instructions are scored against the sample in about a second with numpy alone).
  It never looks at evaluation references. Ties: the smallest instr_id (string order).
* **retrieval** — for each evaluation path, the train path with the most similar turn
  pattern, and that path's *first* instruction. A path's pattern is one symbol per move
  (:func:`turn_symbols`); similarity = Levenshtein distance between the symbol sequences,
  ties broken by the absolute difference in path distance (metres), then by the smaller
  train path id.

Both produce the ``generations`` table of the Generate stage (model, split, path_id,
instr_id, decoding, text); ``instr_id`` is the evaluation path's first instruction id, as
Generate writes it.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from pipeline.errors import InputError, require_columns
from pipeline.language.nlp import r2r_tokenize

GENERATION_COLUMNS = ["model", "split", "path_id", "instr_id", "decoding", "text"]
MODELS = {"constant": "floor_constant", "retrieval": "floor_retrieval"}

# Heading-change bins (degrees of the turn, positive = clockwise = to the right, Matterport
# heading = atan2(dx, dy)). Upper bounds of |turn| for straight / slight / turn; beyond the
# last one the agent turns around. Consecutive R2R edges in a corridor deviate by up to
# ~25 degrees, hence the wide "straight" bin.
STRAIGHT_DEG, SLIGHT_DEG, TURN_DEG = 30.0, 75.0, 150.0
HEADING_NAMES = ("straight", "slight_left", "left", "slight_right", "right", "around")
# |edge elevation| above this (radians, ~11.5 degrees) is a move up or down stairs: the R2R
# edge elevations have a trough between flat floors (< 0.1) and stairs (0.3-0.7).
ELEVATION_RAD = 0.2
VERTICAL_NAMES = ("", "up", "down")


# ----------------------------------------------------------------------------- evaluation targets

def first_instructions(instructions: pd.DataFrame, source: str = "instructions") -> pd.DataFrame:
    """split, path_id, instr_id, text of each path's first instruction (smallest k of ``{path_id}_{k}``)."""
    require_columns(instructions, ["split", "instr_id", "path_id", "text"], source)
    ins = instructions[["split", "instr_id", "path_id", "text"]].copy()
    k = pd.to_numeric(ins["instr_id"].astype(str).str.rsplit("_", n=1).str[-1], errors="coerce")
    if k.isna().any():
        bad = ins.loc[k.isna(), "instr_id"].iloc[0]
        raise InputError(source, bad, "instr_id", "'{path_id}_{k}' with an integer k", bad)
    ins["_k"] = k.astype(np.int64)
    ins = ins.sort_values(["split", "path_id", "_k"], kind="stable")
    return ins.drop_duplicates(["split", "path_id"]).drop(columns="_k").reset_index(drop=True)


def evaluation_targets(paths: pd.DataFrame, instructions: pd.DataFrame, splits) -> pd.DataFrame:
    """The paths a floor writes for: every path of ``splits`` that has an instruction (as
    Generate, which decodes one item per path of the instructions table), with its first
    instruction id; sorted by split order then path id."""
    require_columns(paths, ["split", "path_id", "scan", "path", "heading", "distance"], "paths")
    first = first_instructions(instructions)
    p = paths[paths["split"].isin(list(splits))]
    t = p.merge(first[["split", "path_id", "instr_id"]], on=["split", "path_id"], how="inner")
    order = {s: n for n, s in enumerate(splits)}
    t = t.assign(_o=t["split"].map(order)).sort_values(["_o", "path_id"], kind="stable")
    return t.drop(columns="_o").reset_index(drop=True)


def _generations(targets: pd.DataFrame, model: str, decoding: str, texts) -> pd.DataFrame:
    return pd.DataFrame({"model": model, "split": targets["split"].astype(str).to_numpy(),
                         "path_id": targets["path_id"].to_numpy(), "instr_id": targets["instr_id"].astype(str).to_numpy(),
                         "decoding": decoding, "text": np.asarray(texts, dtype=object)})[GENERATION_COLUMNS]


# ----------------------------------------------------------------------------- constant floor

def _type_sets(token_lists: list[list[str]]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per text: sorted unique unigram ids and unique bigram ids (shared id spaces)."""
    uni_vocab: dict[str, int] = {}
    bi_vocab: dict[tuple[int, int], int] = {}
    unis, bis = [], []
    for toks in token_lists:
        ids = [uni_vocab.setdefault(t, len(uni_vocab)) for t in toks]
        unis.append(np.unique(np.asarray(ids, dtype=np.int64)))
        bis.append(np.unique(np.asarray([bi_vocab.setdefault(b, len(bi_vocab)) for b in zip(ids, ids[1:])],
                                        dtype=np.int64)))
    return unis, bis


# Features seen in at least this many sample texts go through a dense BLAS product; the
# rest (most features, few sample texts each) through explicit (text, sample text) pairs.
_DENSE_DF = 32


def _set_f1_to_sample(sets: list[np.ndarray], sample: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """(N, S) F1 of every set against the sets ``sample`` indexes: 2|A∩B| / (|A| + |B|), 0 when both empty.

    |A∩B| for all pairs is a sparse product, split by how many sample texts hold a feature:
    frequent features ("the", "turn left") as a dense float32 matmul, rare ones by counting
    the (text, sample text) pairs that share them (``np.bincount``). Features absent from the
    sample never overlap and are dropped.
    """
    S = len(sample)
    sizes = np.array([len(s) for s in sets], dtype=np.float64)
    s_feat = np.concatenate([sets[j] for j in sample] + [np.zeros(0, np.int64)])
    s_col = np.repeat(np.arange(S), [len(sets[j]) for j in sample])
    feats, inv, df = np.unique(s_feat, return_inverse=True, return_counts=True)
    dense = df >= _DENSE_DF
    # feature -> dense column (or -1); rare feature -> its sample columns as a CSR slice
    dcol = np.full(len(feats), -1, dtype=np.int64)
    dcol[dense] = np.arange(int(dense.sum()))
    Y = np.zeros((int(dense.sum()), S), dtype=np.float32)
    m = dense[inv]
    Y[dcol[inv[m]], s_col[m]] = 1.0
    order = np.argsort(inv, kind="stable")
    csr_cols = s_col[order]
    csr_start = np.concatenate([[0], np.cumsum(df)[:-1]])
    out = np.zeros((len(sets), S), dtype=np.float32)
    for a in range(0, len(sets), chunk):
        rows = sets[a:a + chunk]
        n = len(rows)
        lens = np.array([len(r) for r in rows], dtype=np.int64)
        flat = np.concatenate(list(rows) + [np.zeros(0, np.int64)])
        rid = np.repeat(np.arange(n), lens)
        pos = np.searchsorted(feats, flat)
        ok = pos < len(feats)
        ok[ok] = feats[pos[ok]] == flat[ok]
        rid, pos = rid[ok], pos[ok]
        d = dense[pos]
        X = np.zeros((n, len(Y)), dtype=np.float32)
        X[rid[d], dcol[pos[d]]] = 1.0
        block = X @ Y
        rid, pos = rid[~d], pos[~d]
        cnt = df[pos]
        off = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        cols = csr_cols[np.repeat(csr_start[pos], cnt) + off]
        block += np.bincount(np.repeat(rid, cnt) * S + cols, minlength=n * S).reshape(n, S)
        out[a:a + n] = block
    denom = sizes[:, None] + sizes[sample][None, :]
    return np.divide(2.0 * out, denom, out=np.zeros_like(out), where=denom > 0)


def constant_choice(train_instructions: pd.DataFrame, sample_size: int = 1000, seed: int = 0) -> dict:
    """The train instruction with the highest mean similarity to a seeded sample of the others.

    Similarity = mean of unigram-type F1 and bigram-type F1 of the R2R tokens. Input order
    does not matter (instructions are sorted by instr_id first); an instruction in the sample
    is not compared with itself. Returns instr_id, path_id, text, score (the mean similarity),
    sample_size (the number actually sampled) and n_candidates.
    """
    require_columns(train_instructions, ["instr_id", "path_id", "text"], "train instructions")
    ins = train_instructions.sort_values("instr_id", key=lambda s: s.astype(str), kind="stable").reset_index(drop=True)
    if len(ins) < 2:
        raise InputError("train instructions", None, "text", "at least 2 train instructions to choose from", len(ins))
    if sample_size < 1:
        raise ValueError(f"constant_choice: sample_size must be >= 1, got {sample_size}")
    texts = ins["text"].astype(str).tolist()
    unis, bis = _type_sets([r2r_tokenize(t) for t in texts])
    n = len(ins)
    rng = np.random.default_rng(seed)
    sample = np.sort(rng.choice(n, size=min(sample_size, n), replace=False))
    sim = 0.5 * (_set_f1_to_sample(unis, sample) + _set_f1_to_sample(bis, sample))
    counts = np.full(n, len(sample), dtype=np.float64)
    sim[sample, np.arange(len(sample))] = 0.0  # no self-comparison
    counts[sample] -= 1
    mean = np.divide(sim.sum(1, dtype=np.float64), counts, out=np.zeros(n), where=counts > 0)
    best = int(np.argmax(mean))  # first maximum = smallest instr_id
    r = ins.iloc[best]
    return {"instr_id": str(r["instr_id"]), "path_id": int(r["path_id"]), "text": str(r["text"]),
            "score": float(mean[best]), "sample_size": int(len(sample)), "n_candidates": n}


def constant_generations(targets: pd.DataFrame, text: str, model: str = MODELS["constant"]) -> pd.DataFrame:
    return _generations(targets, model, "constant", [text] * len(targets))


# ----------------------------------------------------------------------------- turn patterns

def _wrap_deg(x: np.ndarray) -> np.ndarray:
    """Radians -> degrees in (-180, 180]."""
    d = np.degrees(x) % 360.0
    return np.where(d > 180.0, d - 360.0, d)


def heading_bins(turn_deg: np.ndarray) -> np.ndarray:
    """Turn (degrees, + = right) -> index into HEADING_NAMES."""
    a = np.abs(turn_deg)
    right = turn_deg > 0
    return np.select([a <= STRAIGHT_DEG, a <= SLIGHT_DEG, a <= TURN_DEG],
                     [0, np.where(right, 3, 1), np.where(right, 4, 2)], 5).astype(np.int8)


def vertical_bins(elevation: np.ndarray) -> np.ndarray:
    """Edge elevation (radians, + = up) -> index into VERTICAL_NAMES (0 flat, 1 up, 2 down)."""
    return np.select([elevation > ELEVATION_RAD, elevation < -ELEVATION_RAD], [1, 2], 0).astype(np.int8)


def symbol_name(sym: int) -> str:
    """'left', 'straight+up', ... for a symbol of :func:`turn_symbols`."""
    h, v = HEADING_NAMES[sym // len(VERTICAL_NAMES)], VERTICAL_NAMES[sym % len(VERTICAL_NAMES)]
    return f"{h}+{v}" if v else h


def turn_symbols(paths: pd.DataFrame, edges: pd.DataFrame, source: str = "paths") -> list[np.ndarray]:
    """One int8 symbol per move of each path (row order of ``paths``).

    symbol = 3 * heading bin + vertical bin. The heading bin is the move's edge heading
    relative to the agent's heading before it: the previous edge's heading, or for the
    first move the path's start ``heading`` (the agent turns in place, then walks). The
    vertical bin comes from the edge's elevation. A hop that is not an edge of ``edges`` is an
    InputError naming the path.
    """
    require_columns(paths, ["path_id", "scan", "path", "heading"], source)
    require_columns(edges, ["scan", "src", "dst", "heading", "elevation"], "edges")
    vps = [list(p) for p in paths["path"]]
    n_moves = np.array([max(len(v) - 1, 0) for v in vps], dtype=np.int64)
    row = np.repeat(np.arange(len(vps)), n_moves)
    src = [a for v in vps for a in v[:-1]]
    dst = [b for v in vps for b in v[1:]]
    hops = pd.DataFrame({"scan": np.repeat(paths["scan"].astype(str).to_numpy(), n_moves),
                         "src": pd.array(src, dtype=object), "dst": pd.array(dst, dtype=object)})
    e = edges[["scan", "src", "dst", "heading", "elevation"]].astype({"scan": str, "src": str, "dst": str})
    e = e.drop_duplicates(["scan", "src", "dst"])
    hops = hops.astype(str).merge(e, on=["scan", "src", "dst"], how="left", sort=False)
    missing = hops["heading"].isna().to_numpy()
    if missing.any():
        k = int(np.argmax(missing))
        raise InputError(source, paths["path_id"].iloc[row[k]], "path",
                         f"consecutive viewpoints joined by an edge of scan {hops.scan[k]} in the edges table",
                         f"{hops.src[k]} -> {hops.dst[k]}")
    head = hops["heading"].to_numpy(np.float64)
    first = np.zeros(len(head), dtype=bool)
    starts = np.concatenate([[0], np.cumsum(n_moves)[:-1]])
    first[starts[n_moves > 0]] = True
    prev = np.empty_like(head)
    prev[1:] = head[:-1]
    prev[first] = paths["heading"].to_numpy(np.float64)[row[first]]
    sym = heading_bins(_wrap_deg(head - prev)) * len(VERTICAL_NAMES) + vertical_bins(hops["elevation"].to_numpy(np.float64))
    return np.split(sym.astype(np.int8), np.cumsum(n_moves)[:-1])


# ----------------------------------------------------------------------------- edit distance

def _padded(seqs: list[np.ndarray], pad: int) -> tuple[np.ndarray, np.ndarray]:
    lens = np.array([len(s) for s in seqs], dtype=np.int64)
    out = np.full((len(seqs), max(int(lens.max(initial=0)), 1)), pad, dtype=np.int16)
    for i, s in enumerate(seqs):
        out[i, :len(s)] = s
    return out, lens


def edit_distance_matrix(a: list[np.ndarray], b: list[np.ndarray], chunk: int = 256) -> np.ndarray:
    """(len(a), len(b)) Levenshtein distances (unit costs), the DP vectorised over all pairs.

    The DP runs over padded sequences, one (chunk x len(b)) array per cell; each pair's
    distance is read at its own (len_a, len_b) cell as rows of that length finish.
    """
    A, la = _padded(a, -1)
    B, lb = _padded(b, -2)
    nb, Lb = B.shape
    out = np.zeros((len(a), nb), dtype=np.int16)
    cols = np.arange(nb)
    for s in range(0, len(a), chunk):
        Ac, lac = A[s:s + chunk], la[s:s + chunk]
        c = len(Ac)
        prev = np.broadcast_to(np.arange(Lb + 1, dtype=np.int16)[:, None, None], (Lb + 1, c, nb)).copy()
        res = np.empty((c, nb), dtype=np.int16)
        done = lac == 0
        res[done] = lb[None, :].astype(np.int16)
        for i in range(1, int(lac.max(initial=0)) + 1):
            cur = np.empty_like(prev)
            cur[0] = i
            ai = Ac[:, i - 1][:, None]
            for j in range(1, Lb + 1):
                sub = prev[j - 1] + (ai != B[None, :, j - 1])
                np.minimum(np.minimum(prev[j], cur[j - 1]) + 1, sub, out=cur[j])
            rows = np.flatnonzero(lac == i)
            if len(rows):
                res[rows] = cur[lb[None, :], rows[:, None], cols[None, :]]
            prev = cur
        out[s:s + c] = res
    return out


# ----------------------------------------------------------------------------- retrieval floor

def retrieve(eval_paths: pd.DataFrame, train_paths: pd.DataFrame, edges: pd.DataFrame,
             chunk: int = 512) -> pd.DataFrame:
    """For each evaluation path (row order kept): the nearest train path by turn pattern.

    Nearest = smallest edit distance between :func:`turn_symbols` sequences, then smallest
    |distance difference| (m), then smallest train path id. Distances are computed once per
    pair of *distinct* sequences (R2R train: 4,675 paths, far fewer patterns). Returns
    eval columns split, path_id plus train_path_id, edit_distance, distance_diff.
    """
    require_columns(train_paths, ["path_id", "distance"], "train paths")
    require_columns(eval_paths, ["split", "path_id", "distance"], "evaluation paths")
    if not len(train_paths):
        raise InputError("train paths", None, "split", "at least one train path", 0)
    tr = train_paths.sort_values("path_id", kind="stable").reset_index(drop=True)
    t_syms = turn_symbols(tr, edges, "train paths")
    e_syms = turn_symbols(eval_paths, edges, "evaluation paths")
    t_keys = pd.Series([s.tobytes() for s in t_syms])
    e_keys = pd.Series([s.tobytes() for s in e_syms])
    t_code, t_uniq = pd.factorize(t_keys)
    e_code, e_uniq = pd.factorize(e_keys)
    t_rep = [t_syms[i] for i in pd.Series(np.arange(len(t_code))).groupby(t_code).first().to_numpy()]
    e_rep = [e_syms[i] for i in pd.Series(np.arange(len(e_code))).groupby(e_code).first().to_numpy()]
    ed_u = edit_distance_matrix(e_rep, t_rep)
    t_dist = tr["distance"].to_numpy(np.float64)
    e_dist = eval_paths["distance"].to_numpy(np.float64)
    best = np.empty(len(eval_paths), dtype=np.int64)
    best_ed = np.empty(len(eval_paths), dtype=np.int64)
    for s in range(0, len(eval_paths), chunk):
        ed = ed_u[e_code[s:s + chunk]][:, t_code]
        m = ed.min(1, keepdims=True)
        dd = np.abs(e_dist[s:s + chunk, None] - t_dist[None, :])
        dd = np.where(ed == m, dd, np.inf)
        best[s:s + chunk] = dd.argmin(1)  # first minimum = smallest train path id (sorted)
        best_ed[s:s + chunk] = m[:, 0]
    return pd.DataFrame({"split": eval_paths["split"].astype(str).to_numpy(),
                         "path_id": eval_paths["path_id"].to_numpy(),
                         "train_path_id": tr["path_id"].to_numpy()[best], "edit_distance": best_ed,
                         "distance_diff": np.abs(e_dist - t_dist[best])})


def retrieval_generations(targets: pd.DataFrame, train_paths: pd.DataFrame, train_instructions: pd.DataFrame,
                          edges: pd.DataFrame, model: str = MODELS["retrieval"]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(generations, provenance): each target gets the first instruction of its retrieved
    train path; provenance = :func:`retrieve`'s table plus ``train_instr_id``. Train paths
    without an instruction are not candidates."""
    first = first_instructions(train_instructions, "train instructions").drop_duplicates("path_id")
    cand = train_paths[train_paths["path_id"].isin(first["path_id"])]
    hit = retrieve(targets, cand, edges)
    f = first.set_index("path_id")
    hit["train_instr_id"] = f.loc[hit["train_path_id"], "instr_id"].astype(str).to_numpy()
    return _generations(targets, model, "retrieval", f.loc[hit["train_path_id"], "text"].astype(str).to_numpy()), hit


def floor_generations(paths: pd.DataFrame, instructions: pd.DataFrame, edges: pd.DataFrame, splits,
                      train_split: str = "train", sample_size: int = 1000, seed: int = 0) -> dict:
    """Both floors for every path of ``splits`` -> {"generations", "retrieval", "constant"}.

    ``paths`` / ``instructions``: canonical tables holding the train split and the
    evaluation splits (R2R and R4R rows may be concatenated: they are told apart by split).
    """
    require_columns(paths, ["split", "path_id"], "paths")
    require_columns(instructions, ["split", "instr_id", "path_id", "text"], "instructions")
    train_p = paths[paths["split"] == train_split]
    train_i = instructions[instructions["split"] == train_split]
    if not len(train_i):
        raise InputError("instructions", None, "split", f"instructions of the train split {train_split!r}",
                         sorted(instructions["split"].astype(str).unique()))
    targets = evaluation_targets(paths, instructions, splits)
    const = constant_choice(train_i, sample_size, seed)
    gen_r, hit = retrieval_generations(targets, train_p, train_i, edges)
    gens = pd.concat([constant_generations(targets, const["text"]), gen_r], ignore_index=True)
    return {"generations": gens, "retrieval": hit, "constant": const}
