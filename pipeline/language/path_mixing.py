"""Path Mixing (paper section "Path Mixing"): new instruction-trajectory pairs inside one house.

Units. A *micro-instruction* is one sub-instruction of a source instruction together with
its ``chunk_view`` span ``[s, e]`` (1-based viewpoints of the source path); its *segment* is
``path[s-1:e]``. Micro-instructions without a NOUN and a VERB are dropped first (paper: "to
avoid partial or inconsequential (wait there) actions"). A surviving span with ``s == e``
covers no edge ("and stop next to the chair"): its text is appended to the micro-instruction
of the same instruction that ends at that viewpoint (or prefixed to the one starting there),
so every unit moves along at least one edge. Roles come from the source path: a *start*
segment begins at the path's first viewpoint, an *end* segment stops at its last, the rest
are *transitions*. Micro-instructions of one role over the same viewpoint sequence (shared by
several annotators or source paths) form one unit; when a unit is used, its text is drawn
at random from them (criterion 4).

Chaining. A new trajectory is start unit + zero or more transition units + end unit, each
unit beginning where the previous one stopped, with
  (1) every edge except the first and the last (those touching the start and end nodes) at
      most ``max_step`` (3 m) long;
  (2) no viewpoint visited twice and no turn sharper than ``max_turn_deg`` (150 degrees) at a
      junction between units (headings from the edges table);
  (3) start and end viewpoints not joined by an edge;
  (4) random text per unit, as above;
plus a total length in ``[min_length, max_length]`` (5-20 m) and, by default, a trajectory that
is not one of the source paths (re-labelling a source path is not new data).

Speed. All walks of a batch advance together: units are indexed by start node (CSR over
global node ids), each step samples ``candidates`` units per walk and checks (1)-(3) with
array ops, and visited nodes are a (walks, nodes-per-scan) boolean matrix. Pairs are deduped
by a 64-bit hash of their micro-instruction sequence. Python runs per batch and per step, and
per output row only when the final tables are assembled.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import pandas as pd
import pyarrow as pa

from pipeline.dataset.importer import ARROW_SCHEMAS as _CANONICAL
from pipeline.errors import InputError

# Figures reported in the paper (section "Path Mixing"), generated from FGR2R train.
PAPER_STATS = {
    "pairs": 162_000,
    "views_per_trajectory": 7.27,
    "mean_path_length_m": 14.4,
    "words_per_instruction": 82.0,
    "min_path_length_m": 5.0,
    "max_path_length_m": 20.0,
}

PATH_COLUMNS = ["split", "path_id", "scan", "path", "heading", "distance"]
INSTRUCTION_COLUMNS = ["split", "instr_id", "path_id", "text", "sub_instructions", "chunk_view"]
MIX_PATH_EXTRA = ["source_path_ids"]           # per unit, the source path of its chosen text
MIX_INSTR_EXTRA = ["source_instr_ids", "source_spans"]  # per unit, source instruction and its span(s)

# Parquet schemas (canonical + provenance) for pa.Table.from_pandas(df, schema=...).
ARROW_SCHEMAS = {
    "paths": pa.schema(list(_CANONICAL["paths"]) + [("source_path_ids", pa.list_(pa.int64()))]),
    "instructions": pa.schema(list(_CANONICAL["instructions"]) + [
        ("source_instr_ids", pa.list_(pa.string())),
        ("source_spans", pa.list_(pa.list_(pa.list_(pa.int64()))))]),
}

START, TRANS, END = 0, 1, 2

PosFilter = Callable[[Sequence[str]], np.ndarray]
Progress = Callable[[str, float], None]

_HASH_MUL = np.uint64(0x9E3779B97F4A7C15)


# ------------------------------------------------------------------------------ POS filter

def spacy_pos_filter(texts: Sequence[str], model: str | None = None, batch_size: int = 512) -> np.ndarray:
    """True where a text has at least one NOUN and one VERB (spaCy coarse POS).

    Only the tagger path is needed, so the parser is disabled for the call (the shared
    pipeline object from :func:`pipeline.language.nlp.load_nlp` is not modified).
    """
    from pipeline.language.nlp import DEFAULT_MODEL, load_nlp

    nlp = load_nlp(model or DEFAULT_MODEL)
    disable = [c for c in ("parser",) if c in nlp.pipe_names]
    out = np.zeros(len(texts), dtype=bool)
    for i, doc in enumerate(nlp.pipe(list(texts), batch_size=batch_size, disable=disable)):
        pos = {t.pos_ for t in doc}
        out[i] = "NOUN" in pos and "VERB" in pos
    return out


# ------------------------------------------------------------------- micro-instructions

def _span_error(instr_id, expected, got):
    return InputError("instructions", instr_id, "chunk_view", expected, got)


def build_micro_instructions(paths: pd.DataFrame, instructions: pd.DataFrame,
                             pos_filter: PosFilter | None = None) -> tuple[pd.DataFrame, dict]:
    """Source instructions -> one row per micro-instruction (after POS filter and folding).

    Returns ``(micro, counts)``; ``micro`` columns: scan, path_id, instr_id, heading, text,
    s, e (1-based span on the source path), path_len, nodes (tuple of viewpoint ids),
    spans (the source spans folded into it). ``counts``: source instructions used and the
    skips (no chunk_view, path too short, POS-filtered, unattachable stops).
    """
    for df, name, cols in ((paths, "paths", ["split", "path_id", "scan", "path", "heading"]),
                           (instructions, "instructions", ["split", "instr_id", "path_id", "sub_instructions", "chunk_view"])):
        missing = [c for c in cols if c not in df.columns]
        if missing:
            raise InputError(name, None, ", ".join(missing), f"columns {cols}", list(df.columns))
    counts = {"source_instructions": int(len(instructions)), "skipped_no_chunk_view": 0,
              "skipped_short_path": 0, "micro_total": 0, "micro_pos_dropped": 0,
              "micro_stop_unattached": 0}
    has_cv = instructions["chunk_view"].map(lambda v: v is not None and not (isinstance(v, float) and np.isnan(v)))
    if not has_cv.any():
        raise InputError("instructions", None, "chunk_view",
                         "sub-instruction viewpoint spans (FGR2R chunk_view) on at least one instruction; "
                         "splits without them (R2R train) need the AlignSubInstructions stage first",
                         f"None for all {len(instructions)} instructions")
    counts["skipped_no_chunk_view"] = int((~has_cv).sum())
    ins = instructions[has_cv]
    pcols = paths[["split", "path_id", "scan", "path", "heading"]]
    m = ins.merge(pcols, on=["split", "path_id"], how="left", validate="many_to_one")
    if m["scan"].isna().any():
        bad = m.loc[m["scan"].isna(), "instr_id"].iloc[0]
        raise InputError("instructions", bad, "path_id", "a path_id present in the paths table (same split)",
                         m.loc[m["scan"].isna(), "path_id"].iloc[0])

    # Flatten with validation (one pass per instruction: needed to name the bad record).
    recs = []  # (row, sub_idx, text, s, e)
    plen = m["path"].map(len).to_numpy()
    for r, (iid, subs, cv, n) in enumerate(zip(m["instr_id"], m["sub_instructions"], m["chunk_view"], plen)):
        if n < 2:
            counts["skipped_short_path"] += 1
            continue
        subs = list(subs) if subs is not None else []
        cv = list(cv)
        if len(subs) != len(cv):
            raise _span_error(iid, f"one span per sub-instruction ({len(subs)})", f"{len(cv)} spans")
        for k, (t, sp) in enumerate(zip(subs, cv)):
            try:
                s, e = int(sp[0]), int(sp[1])
                if len(sp) != 2:
                    raise ValueError
            except (TypeError, ValueError, IndexError):
                raise _span_error(iid, "[start, end] integer pairs", list(sp) if hasattr(sp, "__len__") else sp) from None
            if not (1 <= s <= e <= n):
                raise _span_error(iid, f"1 <= start <= end <= {n} (path length)", [s, e])
            recs.append((r, k, str(t).strip(), s, e))
    counts["micro_total"] = len(recs)
    if not recs:
        return _empty_micro(), counts

    texts = [x[2] for x in recs]
    uniq, inv = np.unique(np.asarray(texts, dtype=object), return_inverse=True)
    filt = pos_filter if pos_filter is not None else spacy_pos_filter
    keep_u = np.asarray(filt(list(uniq)), dtype=bool)
    if keep_u.shape != (len(uniq),):
        raise ValueError(f"pos_filter returned shape {keep_u.shape}, expected ({len(uniq)},)")
    keep = keep_u[inv] & np.array([len(t) > 0 for t in texts])
    counts["micro_pos_dropped"] = int((~keep).sum())

    m_path, m_scan, m_pid = m["path"].to_numpy(object), m["scan"].to_numpy(object), m["path_id"].to_numpy(object)
    m_iid, m_head = m["instr_id"].to_numpy(object), m["heading"].to_numpy(float)
    # Fold zero-edge spans into the neighbour that ends (else starts) at their viewpoint.
    out = []
    i = 0
    while i < len(recs):
        r = recs[i][0]
        j = i
        while j < len(recs) and recs[j][0] == r:
            j += 1
        group = [recs[k] for k in range(i, j) if keep[k]]
        units, pending = [], []  # units: [text_parts, s, e, spans]
        for (_, _, t, s, e) in group:
            if s == e:
                if units and units[-1][2] == s:
                    units[-1][0].append(t)
                    units[-1][3].append([s, e])
                else:
                    pending.append((t, s))
                continue
            parts, spans = [], []
            for pt, ps in pending:
                if ps == s:
                    parts.append(pt)
                    spans.append([ps, ps])
                else:
                    counts["micro_stop_unattached"] += 1
            pending = []
            units.append([parts + [t], s, e, spans + [[s, e]]])
        counts["micro_stop_unattached"] += len(pending)
        path = list(m_path[r])
        for parts, s, e, spans in units:
            out.append((m_scan[r], m_pid[r], m_iid[r], float(m_head[r]),
                        " ".join(parts), s, e, len(path), tuple(path[s - 1:e]), spans))
        i = j
    micro = pd.DataFrame(out, columns=_MICRO_COLUMNS)
    return micro, counts


_MICRO_COLUMNS = ["scan", "path_id", "instr_id", "heading", "text", "s", "e", "path_len", "nodes", "spans"]


def _empty_micro() -> pd.DataFrame:
    return pd.DataFrame({c: pd.Series(dtype=object) for c in _MICRO_COLUMNS})


# ------------------------------------------------------------------------ graph index

class _NodeIndex:
    """Global integer ids over (scan, viewpoint), scan-local ranks, and an edge hash table."""

    def __init__(self, viewpoints: pd.DataFrame, edges: pd.DataFrame):
        for df, name, cols in ((viewpoints, "viewpoints", ["scan", "viewpoint"]),
                               (edges, "edges", ["scan", "src", "dst", "distance", "heading"])):
            missing = [c for c in cols if c not in df.columns]
            if missing:
                raise InputError(name, None, ", ".join(missing), f"columns {cols}", list(df.columns))
        keys = pd.concat([viewpoints["scan"] + "/" + viewpoints["viewpoint"],
                          edges["scan"] + "/" + edges["src"], edges["scan"] + "/" + edges["dst"]],
                         ignore_index=True)
        self.keys = pd.Index(pd.unique(keys.to_numpy()))
        self.n = len(self.keys)
        scan_of = self.keys.str.split("/", n=1).str[0]
        self.scan_codes, self.scans = pd.factorize(scan_of)
        # Rank of each node inside its scan: visited sets are (walks, max nodes per scan).
        order = np.argsort(self.scan_codes, kind="stable")
        counts = np.bincount(self.scan_codes, minlength=len(self.scans))
        starts = np.repeat(np.cumsum(counts) - counts, counts)
        self.local = np.empty(self.n, np.int64)
        self.local[order] = np.arange(self.n) - starts
        self.max_local = int(counts.max()) if len(counts) else 0
        src = self.keys.get_indexer(edges["scan"] + "/" + edges["src"])
        dst = self.keys.get_indexer(edges["scan"] + "/" + edges["dst"])
        # Undirected: both directions are looked up, the table is expected to list both,
        # but a one-way listing is completed here.
        k = np.concatenate([src * self.n + dst, dst * self.n + src]).astype(np.int64)
        dist = np.concatenate([edges["distance"].to_numpy(float)] * 2)
        head = edges["heading"].to_numpy(float)
        head = np.concatenate([head, np.mod(head + np.pi, 2 * np.pi)])
        k, first = np.unique(k, return_index=True)  # the listed direction wins over the completion
        self.edge_keys, self.edge_dist, self.edge_head = k, dist[first], head[first]

    def ids(self, scan: str, nodes: Sequence[str]) -> np.ndarray:
        return self.keys.get_indexer([f"{scan}/{v}" for v in nodes])

    def padded_ids(self, scans: Sequence[str], node_lists: Sequence[Sequence[str]]) -> np.ndarray:
        """(len, max length) global ids of ragged viewpoint lists, -1 padded (and -1 where unknown)."""
        lens = np.fromiter((len(x) for x in node_lists), np.int64, len(node_lists))
        width = int(lens.max()) if len(lens) else 1
        out = np.full((len(lens), max(width, 1)), -1, np.int64)
        if lens.sum() == 0:
            return out
        flat = np.concatenate([np.asarray(x, dtype=object) for x in node_lists if len(x)])
        scan_rep = np.repeat(np.asarray(scans, dtype=object), lens)
        ids = self.keys.get_indexer(pd.Index(scan_rep + "/" + flat.astype(object)))
        out[np.arange(width)[None, :] < lens[:, None]] = ids  # row-major fill = list order
        return out

    def edge_lookup(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Row into the edge arrays for node pairs (a, b), -1 where no edge."""
        q = a.astype(np.int64) * self.n + b.astype(np.int64)
        pos = np.searchsorted(self.edge_keys, q)
        pos = np.minimum(pos, len(self.edge_keys) - 1)
        hit = (self.edge_keys[pos] == q) & (a >= 0) & (b >= 0) if len(self.edge_keys) else np.zeros(q.shape, bool)
        return np.where(hit, pos, -1)


class _Units:
    """Per-role unit arrays: node sequences, lengths, headings, text pools, CSR by start node."""

    def __init__(self, micro: pd.DataFrame, index: _NodeIndex, max_step: float):
        self.index = index
        n_micro = len(micro)
        self.micro = micro.reset_index(drop=True)
        is_start = (self.micro["s"] == 1).to_numpy()
        is_end = (self.micro["e"] == self.micro["path_len"]).to_numpy()
        role_rows = []
        for role, mask in ((START, is_start), (END, is_end), (TRANS, ~is_start & ~is_end)):
            idx = np.nonzero(mask)[0]
            role_rows.append(pd.DataFrame({"role": role, "micro": idx}))
        pool = pd.concat(role_rows, ignore_index=True)
        key = self.micro["scan"].to_numpy(object)[pool["micro"]] + "|" + \
            self.micro["nodes"].map("/".join).to_numpy(object)[pool["micro"]]
        pool["key"] = pool["role"].astype(str).to_numpy(object) + "|" + key
        pool = pool.sort_values(["key", "micro"], kind="stable").reset_index(drop=True)
        codes, uniq = pd.factorize(pool["key"], sort=True)
        pool["unit"] = codes
        n_units = len(uniq)
        first = np.searchsorted(codes, np.arange(n_units))
        self.text_off = first
        self.text_cnt = np.diff(np.append(first, len(codes)))
        self.pool_micro = pool["micro"].to_numpy(np.int64)
        rep = self.pool_micro[first]  # a representative micro-instruction per unit
        self.role = pool["role"].to_numpy()[first]

        lens = self.micro["e"].to_numpy() - self.micro["s"].to_numpy() + 1
        L = int(lens.max()) if n_micro else 2
        nodes = np.full((n_micro, L), -1, np.int64)
        got = index.padded_ids(self.micro["scan"].to_numpy(object), self.micro["nodes"].tolist())
        nodes[:, :got.shape[1]] = got
        if (nodes[np.arange(L)[None, :] < lens[:, None]] < 0).any():
            r = int(np.nonzero(((nodes < 0) & (np.arange(L)[None, :] < lens[:, None])).any(1))[0][0])
            raise InputError("paths", self.micro.at[r, "path_id"], "path",
                             f"viewpoints of scan {self.micro.at[r, 'scan']} in the viewpoints/edges tables",
                             list(self.micro.at[r, "nodes"]))
        e_row = index.edge_lookup(nodes[:, :-1], nodes[:, 1:])
        in_seg = np.arange(L - 1)[None, :] < (lens - 1)[:, None]
        if ((e_row < 0) & in_seg).any():
            r = int(np.nonzero(((e_row < 0) & in_seg).any(1))[0][0])
            k = int(np.nonzero((e_row[r] < 0) & in_seg[r])[0][0])
            nd = self.micro.at[r, "nodes"]
            raise InputError("paths", self.micro.at[r, "path_id"], "path",
                             "consecutive viewpoints joined by an edge", f"{nd[k]} -> {nd[k + 1]}")
        d = np.where(in_seg, index.edge_dist[np.maximum(e_row, 0)], 0.0)
        h = index.edge_head[np.maximum(e_row, 0)]
        ne = lens - 1
        ar = np.arange(n_micro)
        m_len = d.sum(1)
        m_first_h = h[:, 0]
        m_last_h = h[ar, ne - 1]
        # Criterion (1) exempts the trajectory's first and last edge, i.e. a start unit's
        # first edge and an end unit's last edge; transitions have no exemption.
        col = np.arange(L - 1)[None, :]
        m_max_all = d.max(1)
        m_max_nofirst = np.where(col == 0, 0.0, d).max(1)
        m_max_nolast = np.where(col == (ne - 1)[:, None], 0.0, d).max(1)

        self.nodes = nodes[rep]
        self.nn = lens[rep]
        self.length = m_len[rep]
        self.first_head = m_first_h[rep]
        self.last_head = m_last_h[rep]
        self.start_node = self.nodes[:, 0]
        self.end_node = self.nodes[np.arange(n_units), self.nn - 1]
        max_edge = np.select([self.role == START, self.role == END],
                             [m_max_nofirst[rep], m_max_nolast[rep]], m_max_all[rep])
        self.step_ok = max_edge <= max_step
        self.micro_heading = self.micro["heading"].to_numpy(float)

        # CSR over start node for transitions and ends that pass criterion (1) on their own.
        self.csr = {}
        for role in (TRANS, END):
            u = np.nonzero((self.role == role) & self.step_ok)[0]
            u = u[np.argsort(self.start_node[u], kind="stable")]
            off = np.searchsorted(self.start_node[u], np.arange(index.n + 1))
            self.csr[role] = (u, off)
        self.starts = np.nonzero((self.role == START) & self.step_ok)[0]


# ------------------------------------------------------------------------------ walking

def _wrap_abs(a: np.ndarray) -> np.ndarray:
    return np.abs(np.mod(a + np.pi, 2 * np.pi) - np.pi)


def _walk_batch(U: _Units, rng: np.random.Generator, n_walks: int, cfg: dict):
    """Advance ``n_walks`` random walks together; returns (units (M, S) padded -1, counters)."""
    idx = U.index
    S = cfg["max_segments"]
    K = cfg["candidates"]
    max_turn = np.deg2rad(cfg["max_turn_deg"])
    lo, hi = cfg["min_length"], cfg["max_length"]
    start = U.starts[rng.integers(0, len(U.starts), n_walks)]
    W = n_walks
    rows = np.arange(W)
    segs = np.full((W, S), -1, np.int64)
    segs[:, 0] = start
    nseg = np.ones(W, np.int64)
    length = U.length[start].copy()
    cur = U.end_node[start].copy()
    head = U.last_head[start].copy()
    first_node = U.start_node[start]
    target = rng.uniform(lo, hi, W)
    dummy = idx.max_local  # pads map to an always-False column
    visited = np.zeros((W, dummy + 1), bool)
    loc = np.where(U.nodes[start] >= 0, idx.local[np.maximum(U.nodes[start], 0)], dummy)
    visited[rows[:, None], loc] = True
    visited[:, dummy] = False
    alive = length < hi
    done = np.zeros(W, bool)
    ctr = {"walks": W, "dead_end": int((~alive).sum())}  # a start unit alone over the maximum

    def sample(role, w):
        u, off = U.csr[role]
        o = off[cur[w]]
        c = off[cur[w] + 1] - o
        r = (rng.random((len(w), K)) * c[:, None]).astype(np.int64)
        cand = np.where(c[:, None] > 0, u[np.minimum(o[:, None] + r, max(len(u) - 1, 0))] if len(u) else -1, -1)
        ok = cand >= 0
        cs = np.maximum(cand, 0)
        nodes = U.nodes[cs][:, :, 1:]  # the first node is the junction, already visited
        nl = np.where(nodes >= 0, idx.local[np.maximum(nodes, 0)], dummy)
        revisit = visited[w[:, None, None], nl].any(-1)
        turn = _wrap_abs(U.first_head[cs] - head[w][:, None])
        ok &= ~revisit & (turn <= max_turn)
        return cand, cs, ok

    for step in range(1, S):
        w = np.nonzero(alive & ~done)[0]
        if len(w) == 0:
            break
        # End candidates: length window, target reached, start/end not adjacent (3).
        ce, cse, oke = sample(END, w)
        tot = length[w][:, None] + U.length[cse]
        oke &= (tot >= lo) & (tot <= hi)
        adj = idx.edge_lookup(np.repeat(first_node[w][:, None], K, 1), U.end_node[cse]) >= 0
        oke &= ~adj
        reach = oke & (tot >= target[w][:, None])
        # Transition candidates: room left below the maximum length.
        if step < S - 1:
            ct, cst, okt = sample(TRANS, w)
            okt &= (length[w][:, None] + U.length[cst]) < hi
        else:
            ct = cst = None
            okt = np.zeros((len(w), K), bool)
        can_t = okt.any(1)
        pick_end = np.where(reach.any(1), np.argmax(reach, 1), np.argmax(oke, 1))
        end_now = reach.any(1) | (oke.any(1) & ~can_t)
        # Finish.
        we = w[end_now]
        ue = ce[end_now, pick_end[end_now]]
        segs[we, nseg[we]] = ue
        nseg[we] += 1
        length[we] += U.length[ue]
        done[we] = True
        # Extend.
        ext = ~end_now & can_t
        wt = w[ext]
        if len(wt):
            ut = ct[ext, np.argmax(okt[ext], 1)]
            segs[wt, nseg[wt]] = ut
            nseg[wt] += 1
            length[wt] += U.length[ut]
            cur[wt] = U.end_node[ut]
            head[wt] = U.last_head[ut]
            nd = U.nodes[ut]
            visited[wt[:, None], np.where(nd >= 0, idx.local[np.maximum(nd, 0)], dummy)] = True
            visited[:, dummy] = False
        dead = w[~end_now & ~can_t]
        alive[dead] = False
        ctr["dead_end"] += len(dead)
    ctr["unfinished"] = int((alive & ~done).sum())
    return segs[done], ctr


def _row_hash(a: np.ndarray) -> np.ndarray:
    """64-bit hash of each row's non-negative entries in order (pads, -1, are skipped, so
    rows of different widths compare equal when their contents are)."""
    h = np.full(a.shape[0], np.uint64(1469598103934665603))
    with np.errstate(over="ignore"):
        for j in range(a.shape[1]):
            x = a[:, j].astype(np.int64)
            g = (h ^ (x + 1).astype(np.uint64)) * _HASH_MUL
            g ^= g >> np.uint64(29)
            h = np.where(x >= 0, g, h)
    return h


def _node_rows(U: _Units, segs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, H) global node rows of trajectories given their unit rows (pad -1) and node counts."""
    M, S = segs.shape
    valid = segs >= 0
    nn = np.where(valid, U.nn[np.maximum(segs, 0)], 1)
    take = np.where(valid, nn - 1, 0)
    take[:, 0] = np.where(valid[:, 0], nn[:, 0], 0)  # the first unit keeps its first node
    total = take.sum(1)
    H = int(total.max()) if M else 0
    out = np.full((M, H), -1, np.int64)
    off = np.cumsum(take, 1) - take
    L = U.nodes.shape[1]
    for j in range(S):
        for t in range(L):
            src = t if j == 0 else t + 1
            if src >= L:
                continue
            m = valid[:, j] & (t < take[:, j])
            if m.any():
                out[np.nonzero(m)[0], off[m, j] + t] = U.nodes[segs[m, j], src]
    return out, total


# --------------------------------------------------------------------------- main entry

def mix_paths(paths: pd.DataFrame, instructions: pd.DataFrame, viewpoints: pd.DataFrame,
              edges: pd.DataFrame, n_pairs: int, seed: int, pos_filter: PosFilter | None = None,
              progress: Progress | None = None, *, split: str = "pm", id_offset: int = 0,
              min_length: float = 5.0, max_length: float = 20.0, max_step: float = 3.0,
              max_turn_deg: float = 150.0, require_new_trajectory: bool = True,
              batch_walks: int = 32768, candidates: int = 4, max_segments: int = 12,
              max_batches: int = 400, patience: int = 3, text_join: str = "r2r") -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    """Generate up to ``n_pairs`` unique path-mixed pairs from the source tables.

    ``paths``/``instructions``: canonical tables of the source split(s) (instructions need
    ``sub_instructions`` and ``chunk_view``; rows without chunk_view are skipped and counted,
    none at all is an InputError). ``pos_filter(texts) -> bool array`` replaces the default
    spaCy NOUN+VERB filter. Deterministic for a given ``seed``.

    Returns ``(paths_df, instructions_df, stats)``: canonical columns with ``split`` =
    ``split``, integer ``path_id`` from ``id_offset``, one instruction per path
    (``instr_id`` ``{path_id}_0``), its micro-instructions as ``sub_instructions`` and their
    spans on the new path as ``chunk_view``; provenance ``source_path_ids`` (paths) and
    ``source_instr_ids``/``source_spans`` (instructions), one entry per unit. ``stats`` has
    the generation counters and ``stats["summary"] = mix_stats(...)``. ``text_join``: how the
    micro-instructions become one text (:func:`join_micro`). Fewer than
    ``n_pairs`` come back when the sources are exhausted (``stats["exhausted"]``): new
    batches stopped adding pairs for ``patience`` batches in a row.
    """
    if n_pairs < 0:
        raise ValueError(f"n_pairs must be >= 0, got {n_pairs}")
    if text_join not in TEXT_JOINS:
        raise ValueError(f"text_join must be one of {TEXT_JOINS}, got {text_join!r}")
    if not (0 < min_length <= max_length):
        raise ValueError(f"need 0 < min_length <= max_length, got {min_length}, {max_length}")
    rng = np.random.default_rng(seed)
    micro, counts = build_micro_instructions(paths, instructions, pos_filter)
    stats = {**counts, "requested": int(n_pairs), "batches": 0, "walks": 0, "finished_walks": 0,
             "dead_end": 0, "duplicates": 0, "source_trajectory": 0, "exhausted": False}
    index = _NodeIndex(viewpoints, edges)
    cfg = dict(min_length=min_length, max_length=max_length, max_turn_deg=max_turn_deg,
               candidates=candidates, max_segments=max_segments)
    kept = []
    got = 0
    U = None
    if len(micro):
        U = _Units(micro, index, max_step)
        stats["units"] = {"start": int((U.role == START).sum()), "transition": int((U.role == TRANS).sum()),
                          "end": int((U.role == END).sum())}
    if U is not None and len(U.starts) and n_pairs > 0:
        # Hashes of the source trajectories (criterion: new data, not a relabelled source path).
        src_rows = paths[["scan", "path"]]
        src_hash = np.empty(0, np.uint64)
        if require_new_trajectory:
            P = index.padded_ids(src_rows["scan"].to_numpy(object), [list(x) for x in src_rows["path"]])
            src_hash = np.unique(_row_hash(P))
        seen = np.empty(0, np.uint64)
        stale = 0
        while got < n_pairs and stats["batches"] < max_batches:
            segs, ctr = _walk_batch(U, rng, batch_walks, cfg)
            stats["batches"] += 1
            stats["walks"] += ctr["walks"]
            stats["dead_end"] += ctr["dead_end"]
            stats["finished_walks"] += len(segs)
            if require_new_trajectory and len(segs):
                nrows, _ = _node_rows(U, segs)
                is_src = np.isin(_row_hash(nrows), src_hash)
                stats["source_trajectory"] += int(is_src.sum())
                segs = segs[~is_src]
            # Criterion (4): a random text (micro-instruction) for every unit.
            valid = segs >= 0
            cnt = np.where(valid, U.text_cnt[np.maximum(segs, 0)], 1)
            pick = (rng.random(segs.shape) * cnt).astype(np.int64)
            micro_ids = np.where(valid, U.pool_micro[np.where(valid, U.text_off[np.maximum(segs, 0)] + pick, 0)], -1)
            h = _row_hash(micro_ids)
            # First occurrence within the batch, then not seen in earlier batches.
            _, first = np.unique(h, return_index=True)
            first = np.sort(first)
            new = first[~np.isin(h[first], seen)]
            stats["duplicates"] += len(segs) - len(new)
            need = n_pairs - got
            new = new[:need]
            if len(new):
                kept.append(micro_ids[new])
                seen = np.union1d(seen, h[new])
                got += len(new)
            stale = stale + 1 if len(new) < max(1, batch_walks // 1000) else 0
            if progress is not None:
                progress(f"path mixing: {got}/{n_pairs} pairs", min(1.0, got / max(n_pairs, 1)))
            if stale >= patience:
                break
    stats["exhausted"] = got < n_pairs
    S = max_segments
    micro_ids = np.concatenate(kept) if kept else np.full((0, S), -1, np.int64)
    pdf, idf = _assemble(U, micro, micro_ids, split, id_offset, text_join)
    stats["pairs"] = int(len(pdf))
    stats["summary"] = mix_stats(pdf, idf)
    return pdf, idf, stats


TEXT_JOINS = ("r2r", "space")


def join_micro(parts: list[str], how: str = "r2r") -> str:
    """One instruction text from micro-instructions.

    FGR2R's micro-instructions are lower-case word lists without punctuation. ``"space"``
    joins them with spaces (an 80-word run-on, the literal reading of "the final
    instruction combines these micro-instructions"). ``"r2r"`` (default) writes them the way
    R2R annotators do: clauses separated by commas, a capital first letter, a final period.
    Why it matters: speakers are trained on these texts together with R2R's. Measured on
    the embedded world (1,200 iterations, val_unseen), training on the space-joined texts
    taught SAS to drop punctuation and not to stop (58 words per instruction against the
    humans' 38; BLEU-4 27.6 vs 35.1 without path mixing).
    """
    if how == "space":
        return " ".join(parts)
    parts = [p.strip().rstrip(",.;") for p in parts if p.strip()]
    if not parts:
        return ""
    text = ", ".join(parts)
    return text[0].upper() + text[1:] + "."


def _assemble(U, micro: pd.DataFrame, micro_ids: np.ndarray, split: str, id_offset: int, text_join: str = "r2r"):
    """Final canonical tables from (pairs, units) rows of micro-instruction ids."""
    M = len(micro_ids)
    if M == 0 or U is None:
        return (pd.DataFrame({c: pd.Series(dtype=object) for c in PATH_COLUMNS + MIX_PATH_EXTRA}),
                pd.DataFrame({c: pd.Series(dtype=object) for c in INSTRUCTION_COLUMNS + MIX_INSTR_EXTRA}))
    valid = micro_ids >= 0
    mi = np.maximum(micro_ids, 0)
    # A micro-instruction's unit (one in two pools, start and end, maps to either: same nodes).
    unit_of_micro = np.full(len(micro), -1, np.int64)
    unit_of_micro[U.pool_micro] = np.repeat(np.arange(len(U.text_off)), U.text_cnt)
    units = np.where(valid, unit_of_micro[mi], -1)
    rows, total = _node_rows(U, units)
    nn = np.where(valid, U.nn[np.maximum(units, 0)], 1)
    take = np.where(valid, nn - 1, 0)
    take[:, 0] = nn[:, 0]
    off = np.cumsum(take, 1) - take
    names = U.index.keys.str.split("/", n=1).str[1].to_numpy(object)
    scans = U.index.keys.str.split("/", n=1).str[0].to_numpy(object)
    # chunk_view on the new path: unit j covers viewpoints [b_j, b_j + nn_j - 1] (1-based).
    begin = np.where(np.arange(micro_ids.shape[1])[None, :] == 0, 1, off)
    end = begin + nn - 1
    texts = micro["text"].to_numpy(object)
    mpath = micro["path_id"].to_numpy(object)
    minstr = micro["instr_id"].to_numpy(object)
    mspans = micro["spans"].to_numpy(object)
    head = U.micro_heading[mi[:, 0]]
    dist = np.where(valid, U.length[np.maximum(units, 0)], 0.0).sum(1)
    path_ids = np.arange(id_offset, id_offset + M, dtype=np.int64)
    nseg = valid.sum(1)
    begin_l, end_l = begin.tolist(), end.tolist()
    path_col, sub_col, cv_col, sp_col, si_col, ss_col, text_col = [], [], [], [], [], [], []
    for r in range(M):
        k = nseg[r]
        ids = mi[r, :k]
        path_col.append(names[rows[r, :total[r]]].tolist())
        subs = texts[ids].tolist()
        sub_col.append(subs)
        text_col.append(join_micro(subs, text_join))
        cv_col.append([[b, e] for b, e in zip(begin_l[r][:k], end_l[r][:k])])
        sp_col.append(mpath[ids].tolist())
        si_col.append(minstr[ids].tolist())
        ss_col.append(mspans[ids].tolist())
    pdf = pd.DataFrame({"split": split, "path_id": path_ids, "scan": scans[rows[:, 0]],
                        "path": path_col, "heading": head, "distance": dist, "source_path_ids": sp_col})
    idf = pd.DataFrame({"split": split, "instr_id": [f"{p}_0" for p in path_ids], "path_id": path_ids,
                        "text": text_col, "sub_instructions": sub_col, "chunk_view": cv_col,
                        "source_instr_ids": si_col, "source_spans": ss_col})
    return pdf, idf


# -------------------------------------------------------------------------------- stats

def mix_stats(paths_df: pd.DataFrame, instructions_df: pd.DataFrame) -> dict:
    """Dataset statistics of a mixed set next to the paper's: ``{metric: {"ours", "paper"}}``."""
    n = len(paths_df)
    nan = float("nan")
    views = paths_df["path"].map(len) if n else pd.Series(dtype=float)
    words = instructions_df["text"].map(lambda t: len(str(t).split())) if len(instructions_df) else pd.Series(dtype=float)
    ours = {
        "pairs": int(len(instructions_df)),
        "views_per_trajectory": float(views.mean()) if n else nan,
        "mean_path_length_m": float(paths_df["distance"].mean()) if n else nan,
        "words_per_instruction": float(words.mean()) if len(words) else nan,
        "min_path_length_m": float(paths_df["distance"].min()) if n else nan,
        "max_path_length_m": float(paths_df["distance"].max()) if n else nan,
        "micro_instructions_per_instruction": float(instructions_df["sub_instructions"].map(len).mean()) if len(words) else nan,
        "source_paths_per_trajectory": float(paths_df["source_path_ids"].map(lambda s: len(set(s))).mean())
        if n and "source_path_ids" in paths_df else nan,
        "scans": int(paths_df["scan"].nunique()) if n else 0,
    }
    return {k: {"ours": v, "paper": PAPER_STATS.get(k)} for k, v in ours.items()}


def stats_table(summary: dict) -> pd.DataFrame:
    """``mix_stats`` output as a DataFrame (metric, ours, paper) for printing or Parquet."""
    return pd.DataFrame([{"metric": k, "ours": v["ours"], "paper": v["paper"]} for k, v in summary.items()])


# ------------------------------------------------------------------------------- export

def write_r2r_json(paths_df: pd.DataFrame, instructions_df: pd.DataFrame, file) -> Path:
    """Mixed pairs as an FGR2R-style JSON (R2R keys + new_instructions + chunk_view), atomically.

    Delegates to :func:`pipeline.dataset.r2r_json.write_r2r` with ``with_chunks=True``, so the file
    reads back with ``read_fgr2r`` and R2R followers load it as-is; the provenance columns
    stay in the Parquet tables only.
    """
    from pipeline.dataset.r2r_json import write_r2r

    return write_r2r(paths_df, instructions_df, file, with_chunks=True)
