"""Speaker training data: per-trajectory items from the canonical tables + a feature provider.

Feature provider contract (the lead builds one from the perception stages):

* ``provider.dims -> dict`` with ``n_views`` (36), ``view`` (Dv), ``max_objects`` (K),
  ``object`` (Do), ``sem`` (3 * Dg); optionally ``angle`` (trailing angle-feature part of
  Dv, not feature-dropped: the R2R angle features of :func:`view_angle_features`, checked
  on every viewpoint read, because the dataset rewrites them in the agent's frame) and
  ``object_geo`` (trailing geometric part of Do, 4).
* ``provider.get(scan, viewpoint) -> dict`` of numpy float32/bool arrays:
  ``views`` (36, Dv) view features f_c; ``objects`` (36, K, Do) structural encodings
  [ROI feature, cx, cy, size, distance] with ``object_mask`` (36, K) bool; ``view_sem``
  (36, 3Dg) the object-relation-object GloVe triple of each view (zeros where none) with
  ``view_sem_mask`` (36,) bool; ``room_sem`` (3Dg,) the object-in-room encoding with
  ``room_sem_mask`` () bool.

An item is one instruction of one path (T = len(path) steps, one per viewpoint):

* ``actions`` (T, 4) E_a = [cos e, sin e, cos h, sin h] of the move from viewpoint t to t+1.
  Heading h is relative to the agent's current heading, which starts at the path's
  ``heading`` and becomes the heading of the last move; elevation e is the move's own
  elevation (the simulator keeps the camera level when the agent moves, so the agent's
  elevation is 0). Both come from the ``edges`` table (Matterport convention: heading =
  atan2(dx, dy), clockwise from +y; elevation = atan2(dz, hypot(dx, dy))). The last step is
  the STOP action, encoded as zeros: a real move has cos^2 + sin^2 = 1 in both pairs, so
  zeros are unambiguous and need no extra flag.
* ``heading`` (T,) the agent's heading at each step (radians, the panorama's frame, float64).
* the step features stacked over the path (``views`` (T, 36, Dv), ...), **in the agent's
  frame** (:func:`to_agent_frame`): the provider's 36 views are indexed from the panorama's
  heading 0 (``12 * row + column``), the actions from the agent's heading, so at each step
  the 12 heading columns of every elevation row are rolled to start at the view the agent
  faces, and the angle feature part of ``views`` is rewritten with the views' angles
  relative to the agent's heading. Objects, their masks and the view semantics move with
  their views. In the panorama's frame the actions (relative to the agent) and the views
  would be in frames with an offset the model never sees: it could not tell the view it
  walks toward from the one behind it. In the agent's frame, rotating a scene and its path
  together leaves an item unchanged and turning the agent alone changes it.
* ``tokens`` [<BOS>, w_1..w_n, <EOS>]. When ``sub_instructions`` is non-empty the words are
  the concatenation of the sub-instruction tokens, else the tokens of ``text``.
* ``tal_span`` (n+1, 2) 0-based inclusive step span of each target token (w_1..w_n, <EOS>):
  the ``chunk_view`` span (1-based viewpoints) of its sub-instruction; -1 = no alignment
  (no chunk_view, or the <EOS> target), masked out of the TAL loss.

Truncation: an instruction with more than ``max_len - 1`` words keeps its first
``max_len - 1`` words (so input and target have at most ``max_len`` tokens, <EOS>
included); ``SpeakerDataset.n_truncated`` counts them and ``items.truncated`` flags them.
Errors (InputError naming file, record, field): a path longer than ``max_steps``, an
unknown viewpoint, consecutive viewpoints without an edge, bad chunk_view spans, features
of the wrong shape or with NaN/inf.
"""
from __future__ import annotations

import functools
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd
import torch

from pipeline.errors import InputError, require_columns
from pipeline.perception import camera

from model.instruction_vocab import BOS, EOS, PAD, Vocab, tokenize

FEATURE_KEYS = ("views", "objects", "object_mask", "view_sem", "view_sem_mask", "room_sem", "room_sem_mask")
DIM_KEYS = ("n_views", "view", "max_objects", "object", "sem")


# splits whose instructions are machine-made (path mixing): tagged for the speaker (SpeakerConfig.tag_synthetic)
SYNTHETIC_SPLITS = frozenset({"pm"})


# per-view feature keys: their axis 1 (after the step axis) is the 36 views
VIEW_KEYS = ("views", "objects", "object_mask", "view_sem", "view_sem_mask")
HEADING_STEP = np.deg2rad(camera.HEADING_STEP_DEG)
ANGLE_TOL = 1e-4  # how far a provider's angle columns may be from view_angle_features (float32 files)


def view_angle_features(dim: int, heading: np.ndarray | None = None) -> np.ndarray:
    """R2R angle features [sin h, cos h, sin e, cos e] tiled dim/4 times, of the 36 views.

    ``heading`` None: the views' own angles in the panorama's frame, (36, dim), the layout of
    ``pipeline.perception.features.angle_features``. ``heading`` (T,) agent headings: the
    angles of the views of :func:`agent_frame_index` relative to each, (T, 36, dim); view
    ``12 * row + j`` of step t then lies ``30 j`` degrees minus the residual of t's heading
    (what rounding it to a view column left) right of where the agent faces."""
    if dim % 4:
        raise ValueError(f"view_angle_features: dim must be a multiple of 4, got {dim}")
    return _angle_features(dim, None if heading is None else agent_frame_index(heading)[1])


def _angle_features(dim: int, resid: np.ndarray | None) -> np.ndarray:
    """:func:`view_angle_features` from the headings' residuals (None: the panorama's frame)."""
    h, e = camera.view_angles()
    if resid is not None:
        h = h[None, :] - resid[:, None]
        e = np.broadcast_to(e, h.shape)
    base = np.stack([np.sin(h), np.cos(h), np.sin(e), np.cos(e)], -1)
    return np.tile(base.astype(np.float32), dim // 4)  # cast before tiling: the same values, 1/32 the work


def agent_frame_index(heading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Agent headings (...,) (radians, clockwise from +y) -> (view index (..., 36), residual (...,)).

    ``index[..., 12 * row + j]`` is the provider's view ``12 * row + (j + k) mod 12`` with k
    the heading rounded to a view column: column j of the agent frame looks ``30 j`` degrees
    right of the agent. ``residual`` = heading - 30 k degrees, in [-15, 15] degrees."""
    heading = np.asarray(heading, np.float64)
    n = camera.N_HEADINGS
    k = np.rint(heading / HEADING_STEP)
    resid = heading - k * HEADING_STEP
    v = np.arange(camera.N_VIEWS)
    idx = (v // n) * n + (v % n + k.astype(np.int64)[..., None]) % n
    return idx, resid


def to_agent_frame(steps: Sequence[Mapping[str, np.ndarray]], heading: np.ndarray,
                   angle_dim: int = 0) -> dict[str, np.ndarray]:
    """Per-step features (T dicts of (36, ...) arrays, the panorama's frame) -> stacked
    (T, 36, ...) arrays in the agent's frame at each step.

    Every per-view key is gathered with the step's view index (:func:`agent_frame_index`)
    straight into the stacked array: one copy (a stack followed by a gather makes two and
    took over 3x as long at the paper's dims, ``bench/bench_frame.py``); the last
    ``angle_dim`` columns of ``views`` (the R2R angle features) are then rewritten with the
    angles relative to the agent (:func:`view_angle_features`). Keys without a view axis
    (``room_sem``, ``room_sem_mask``) are stacked as they are."""
    idx, resid = agent_frame_index(heading)
    if len(idx) != len(steps):
        raise ValueError(f"to_agent_frame: {len(steps)} steps but {len(idx)} headings")
    out = {}
    for k in steps[0]:
        if k in VIEW_KEYS:
            first = np.asarray(steps[0][k])
            buf = np.empty((len(steps),) + first.shape, first.dtype)
            for t, s in enumerate(steps):
                np.take(s[k], idx[t], axis=0, out=buf[t])
            out[k] = buf
        else:
            out[k] = np.stack([s[k] for s in steps])
    if angle_dim:
        out["views"][..., -angle_dim:] = _angle_features(angle_dim, resid)
    return out


def feature_shapes(dims: Mapping[str, int]) -> dict[str, tuple[int, ...]]:
    V, K = dims["n_views"], dims["max_objects"]
    return {"views": (V, dims["view"]), "objects": (V, K, dims["object"]), "object_mask": (V, K),
            "view_sem": (V, dims["sem"]), "view_sem_mask": (V,), "room_sem": (dims["sem"],),
            "room_sem_mask": ()}


class ArrayFeatureProvider:
    """In-memory provider over ``{(scan, viewpoint): {key: array}}`` (tests, benchmarks)."""

    name = "ArrayFeatureProvider"

    def __init__(self, arrays: Mapping[tuple[str, str], Mapping[str, np.ndarray]], dims: Mapping[str, int]):
        missing = [k for k in DIM_KEYS if k not in dims]
        if missing:
            raise ValueError(f"ArrayFeatureProvider: dims lacks {missing}")
        self._dims = dict(dims)
        self._arrays = dict(arrays)

    @property
    def dims(self) -> dict[str, int]:
        return dict(self._dims)

    def get(self, scan: str, viewpoint: str) -> dict[str, np.ndarray]:
        try:
            return self._arrays[(scan, viewpoint)]
        except KeyError:
            raise InputError(self.name, f"{scan}_{viewpoint}", None, "features for this viewpoint",
                             "no entry") from None

    @classmethod
    def random(cls, keys: Sequence[tuple[str, str]], dims: Mapping[str, int] | None = None, seed: int = 0,
               object_rate: float = 0.6, sem_rate: float = 0.8) -> "ArrayFeatureProvider":
        """Random features for the given (scan, viewpoint) keys (default: small dims)."""
        dims = dict(dims or {"n_views": 36, "view": 64, "max_objects": 4, "object": 20, "sem": 30})
        rng = np.random.default_rng(seed)
        shapes = feature_shapes(dims)
        arrays = {}
        for key in keys:
            a = {"views": rng.standard_normal(shapes["views"], dtype=np.float32),
                 "objects": rng.standard_normal(shapes["objects"], dtype=np.float32),
                 "object_mask": rng.random(shapes["object_mask"]) < object_rate,
                 "view_sem_mask": rng.random(shapes["view_sem_mask"]) < sem_rate,
                 "room_sem": rng.standard_normal(shapes["room_sem"], dtype=np.float32),
                 "room_sem_mask": np.asarray(rng.random() < sem_rate)}
            a["objects"] *= a["object_mask"][..., None]
            a["view_sem"] = rng.standard_normal(shapes["view_sem"], dtype=np.float32) * a["view_sem_mask"][:, None]
            if dims.get("angle"):  # a declared angle part holds the views' real angle features
                a["views"][:, -dims["angle"]:] = view_angle_features(dims["angle"])
            arrays[tuple(key)] = a
        return cls(arrays, dims)


class SpeakerDataset(torch.utils.data.Dataset):
    """One item per instruction; see the module docstring for what an item holds."""

    def __init__(self, paths_df: pd.DataFrame, instructions_df: pd.DataFrame, edges_df: pd.DataFrame,
                 viewpoints_df: pd.DataFrame | None, provider, vocab: Vocab, max_steps: int = 20,
                 max_len: int = 80, name: str = "speaker"):
        if max_len < 2:
            raise ValueError("SpeakerDataset: max_len must be >= 2 (one word + <EOS>)")
        require_columns(paths_df, ["split", "path_id", "scan", "path", "heading"], "paths")
        require_columns(instructions_df, ["split", "instr_id", "path_id", "text"], "instructions")
        require_columns(edges_df, ["scan", "src", "dst", "heading", "elevation"], "edges")
        self.name, self.provider, self.vocab = name, provider, vocab
        self.max_steps, self.max_len = max_steps, max_len
        self.dims = dict(provider.dims)
        self._shapes = feature_shapes(self.dims)
        if self.dims["n_views"] != camera.N_VIEWS:
            raise ValueError(f"SpeakerDataset: the agent frame needs the {camera.N_VIEWS} views of the "
                             f"3 x {camera.N_HEADINGS} grid, the provider has n_views={self.dims['n_views']}")
        self.angle_dim = int(self.dims.get("angle", 0) or 0)
        if self.angle_dim % 4 or self.angle_dim > self.dims["view"]:
            raise ValueError(f"SpeakerDataset: the provider's angle part must be a multiple of 4 columns "
                             f"within the view features ({self.dims['view']}), got {self.angle_dim}")
        self._angles = view_angle_features(self.angle_dim) if self.angle_dim else None
        # each viewpoint's features once they passed _features' checks: a provider serves fixed
        # arrays, and repeating the checks (shapes, finiteness, angle columns) at every read was
        # ~3/4 of a step's cost in every training batch
        self._checked: dict[tuple[str, str], dict[str, np.ndarray]] = {}

        # Only the paths that have instructions: a full paths table (all splits) is fine.
        used = instructions_df[["split", "path_id"]].drop_duplicates()
        paths = paths_df.drop_duplicates(["split", "path_id"]).merge(used, on=["split", "path_id"])
        self._paths = paths
        self._scan = paths["scan"].to_numpy(dtype=object)
        self._vps = [list(p) for p in paths["path"]]
        lens = np.fromiter((len(p) for p in self._vps), dtype=np.int64, count=len(self._vps))
        too_long = np.flatnonzero(lens > max_steps)
        if len(too_long):
            k = int(too_long[0])
            raise InputError("paths", paths["path_id"].iloc[k], "path",
                             f"a trajectory of at most max_steps={max_steps} viewpoints", int(lens[k]))
        empty = np.flatnonzero(lens == 0)
        if len(empty):
            raise InputError("paths", paths["path_id"].iloc[int(empty[0])], "path", "a non-empty path", [])
        self._check_viewpoints(paths, viewpoints_df, lens)
        self._actions, self._headings = self._build_actions(paths, edges_df, lens)
        self._build_items(paths, instructions_df, lens)

    # ------------------------------------------------------------------ building
    @staticmethod
    def _flat(paths, lens):
        pidx = np.repeat(np.arange(len(paths)), lens)
        pos = np.arange(lens.sum()) - np.repeat(np.cumsum(lens) - lens, lens)
        vp = np.concatenate([np.asarray(p, dtype=object) for p in paths["path"]]) if len(paths) else np.array([], object)
        return pidx, pos, vp

    def _check_viewpoints(self, paths, viewpoints_df, lens):
        if viewpoints_df is None:
            return
        require_columns(viewpoints_df, ["scan", "viewpoint"], "viewpoints")
        pidx, pos, vp = self._flat(paths, lens)
        key = self._scan[pidx] + "/" + vp
        known = viewpoints_df["scan"].to_numpy(dtype=object) + "/" + viewpoints_df["viewpoint"].to_numpy(dtype=object)
        bad = ~pd.Index(key).isin(known)  # hashed: np.isin sorts object arrays, ~20 s on R2R
        if bad.any():
            j = int(np.argmax(bad))
            raise InputError("paths", paths["path_id"].iloc[pidx[j]], f"path[{pos[j]}]",
                             f"a viewpoint of scan {self._scan[pidx[j]]} in the viewpoints table", vp[j])

    def _build_actions(self, paths, edges_df, lens) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """E_a per step and the agent's heading at each step (vectorised over all moves of
        all paths): the path's ``heading`` at its first viewpoint, then the heading of the
        move that reached the viewpoint."""
        pidx, pos, vp = self._flat(paths, lens)
        starts = np.cumsum(lens) - lens
        path_heading = paths["heading"].to_numpy(np.float64)
        bad = ~np.isfinite(path_heading)
        if bad.any():
            j = int(np.argmax(bad))
            raise InputError("paths", paths["path_id"].iloc[j], "heading", "a finite heading in radians",
                             paths["heading"].iloc[j])
        is_move = pos < np.repeat(lens, lens) - 1          # every step but the last (STOP)
        src_i = np.flatnonzero(is_move)
        moves = pd.DataFrame({"scan": self._scan[pidx[src_i]], "src": vp[src_i], "dst": vp[src_i + 1]})
        geo = moves.merge(edges_df[["scan", "src", "dst", "heading", "elevation"]]
                          .drop_duplicates(["scan", "src", "dst"]), on=["scan", "src", "dst"], how="left")
        miss = geo["heading"].isna().to_numpy()
        if miss.any():
            j = int(np.argmax(miss))
            i = src_i[j]
            raise InputError("paths", paths["path_id"].iloc[pidx[i]], f"path[{pos[i] + 1}]",
                             f"a viewpoint joined by an edge to path[{pos[i]}] ({vp[i]}) in the edges table",
                             vp[i + 1])
        heading = geo["heading"].to_numpy(np.float64)
        elevation = geo["elevation"].to_numpy(np.float64)
        # Agent heading before each move: the path heading for the first move, else the
        # heading of the previous move of the same path.
        first = pos[src_i] == 0
        prev = np.empty_like(heading)
        prev[1:] = heading[:-1]
        prev[first] = path_heading[pidx[src_i[first]]]
        rel_h = heading - prev
        ea = np.zeros((int(lens.sum()), 4), dtype=np.float32)
        ea[src_i] = np.stack([np.cos(elevation), np.sin(elevation), np.cos(rel_h), np.sin(rel_h)], 1)
        agent = np.empty(int(lens.sum()), np.float64)
        agent[starts] = path_heading
        agent[src_i + 1] = heading                      # src_i + 1: every step but the first
        return ([ea[s:s + n] for s, n in zip(starts, lens)],
                [agent[s:s + n] for s, n in zip(starts, lens)])

    def _build_items(self, paths, instructions_df, lens):
        key = paths[["split", "path_id"]].assign(_p=np.arange(len(paths)))
        instr = instructions_df.merge(key, on=["split", "path_id"], how="left")
        miss = instr["_p"].isna().to_numpy()
        if miss.any():
            j = int(np.argmax(miss))
            raise InputError("instructions", instr["instr_id"].iloc[j], "path_id",
                             "a path of the paths table (same split)", instr["path_id"].iloc[j])
        pidx = instr["_p"].to_numpy(np.int64)
        subs = instr["sub_instructions"] if "sub_instructions" in instr else pd.Series([None] * len(instr))
        chunks = instr["chunk_view"] if "chunk_view" in instr else pd.Series([None] * len(instr))
        max_words = self.max_len - 1
        self._tokens, self._spans, truncated = [], [], np.zeros(len(instr), bool)
        for j, (iid, text, sub, chunk, p) in enumerate(zip(instr["instr_id"], instr["text"], subs, chunks, pidx)):
            T = int(lens[p])
            sub = [] if sub is None or (not isinstance(sub, str) and len(sub) == 0) else list(sub)
            if not isinstance(text, str):
                raise InputError("instructions", iid, "text", "a string", text)
            # The words are always those of ``text``: FGR2R's sub-instructions drop the
            # punctuation (and sometimes words) of the instruction, so building targets from
            # them made val_seen (the split FGR2R covers) a different language from train.
            words = tokenize(text)
            if sub:
                toks = [tokenize(s) for s in sub]
                sub_span = self._token_spans(iid, toks, chunk, T)          # one row per sub-instruction
                span = sub_span[_sub_of_words(words, toks)] if len(sub_span) else np.full((len(words), 2), -1, np.int64)
            else:
                span = np.full((len(words), 2), -1, np.int64)
            if not words:
                raise InputError("instructions", iid, "text", "an instruction with at least one word", text)
            if len(words) > max_words:
                truncated[j] = True
                words, span = words[:max_words], span[:max_words]
            self._tokens.append(np.asarray([BOS] + self.vocab.encode(words) + [EOS], np.int64))
            self._spans.append(np.concatenate([span, [[-1, -1]]]).astype(np.int64))
        self._pidx = pidx
        self.n_truncated = int(truncated.sum())
        self.items = pd.DataFrame({
            "instr_id": instr["instr_id"].to_numpy(), "path_id": instr["path_id"].to_numpy(),
            "split": instr["split"].to_numpy(), "scan": self._scan[pidx], "n_steps": lens[pidx],
            "n_tokens": np.fromiter((len(t) - 1 for t in self._tokens), np.int64, count=len(self._tokens)),
            "truncated": truncated})
        # __getitem__ reads these per item: a DataFrame column lookup costs ~0.25 ms, the array one ~0
        self._item_instr = self.items["instr_id"].to_numpy()
        self._item_path = self.items["path_id"].to_numpy()
        self._item_synthetic = self.items["split"].isin(list(SYNTHETIC_SPLITS)).to_numpy()

    @staticmethod
    def _token_spans(iid, toks, chunk, T) -> np.ndarray:
        """0-based step span of each sub-instruction, (n_sub, 2); (0, 2) without chunk_view."""
        if chunk is None or (not isinstance(chunk, str) and len(chunk) == 0):
            return np.zeros((0, 2), np.int64)
        chunk = [list(c) for c in chunk]
        if len(chunk) != len(toks):
            raise InputError("instructions", iid, "chunk_view",
                             f"one span per sub-instruction ({len(toks)})", len(chunk))
        spans = np.asarray(chunk, dtype=np.int64).reshape(-1, 2) if chunk else np.zeros((0, 2), np.int64)
        bad = (spans[:, 0] < 1) | (spans[:, 1] < spans[:, 0]) | (spans[:, 1] > T)
        if bad.any():
            k = int(np.argmax(bad))
            raise InputError("instructions", iid, f"chunk_view[{k}]",
                             f"a 1-based span [start, end] with 1 <= start <= end <= {T}", chunk[k])
        return spans - 1

    # ------------------------------------------------------------------ access
    def __len__(self) -> int:
        return len(self._tokens)

    def path_index(self, i: int) -> int:
        return int(self._pidx[i])

    def references(self) -> dict[Any, list[list[str]]]:
        """path_id -> tokenised reference instructions (words, truncation-free)."""
        refs: dict[Any, list[list[str]]] = {}
        for pid, t in zip(self.items["path_id"], self._tokens):
            refs.setdefault(pid, []).append(self.vocab.decode(t))
        return refs

    def first_item_per_path(self) -> np.ndarray:
        """Index of the first instruction of every path (decode one instruction per path)."""
        return np.flatnonzero(~self.items["path_id"].duplicated().to_numpy())

    def _features(self, scan: str, vp: str) -> dict[str, np.ndarray]:
        got = self._checked.get((scan, vp))
        if got is not None:
            return got
        feats = self.provider.get(scan, vp)
        where = getattr(self.provider, "name", type(self.provider).__name__)
        out = {}
        for k in FEATURE_KEYS:
            if k not in feats:
                raise InputError(where, f"{scan}_{vp}", k, "a feature array", "missing")
            a = np.asarray(feats[k])
            if a.shape != self._shapes[k]:
                raise InputError(where, f"{scan}_{vp}", k, f"shape {self._shapes[k]}", a.shape)
            if k.endswith("mask"):
                a = a.astype(bool, copy=False)
            elif not np.isfinite(a).all():
                raise InputError(where, f"{scan}_{vp}", k, "finite values (no NaN/inf)",
                                 f"{int((~np.isfinite(a)).sum())} non-finite values")
            else:
                a = a.astype(np.float32, copy=False)
            out[k] = a
        if self._angles is not None:
            dev = float(np.abs(out["views"][:, -self.angle_dim:] - self._angles).max())
            if not dev <= ANGLE_TOL:
                raise InputError(where, f"{scan}_{vp}", f"views[:, -{self.angle_dim}:]",
                                 "the R2R angle features of the 36 views (provider dims 'angle')",
                                 f"values up to {dev:.3g} away from them")
        self._checked[(scan, vp)] = out
        return out

    def __getitem__(self, i: int) -> dict[str, Any]:
        p = int(self._pidx[i])
        scan = self._scan[p]
        steps = [self._features(scan, vp) for vp in self._vps[p]]
        item = to_agent_frame(steps, self._headings[p], self.angle_dim)
        item.update(actions=self._actions[p], heading=self._headings[p], tokens=self._tokens[i],
                    tal_span=self._spans[i], instr_id=self._item_instr[i], path_id=self._item_path[i],
                    synthetic=bool(self._item_synthetic[i]))
        return item


def collate(items: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Pad items to a batch: steps to (B, T, ...), tokens to (B, L).

    Keys: ``actions`` (B,T,4), ``step_mask`` (B,T) bool, the feature keys (B,T,...),
    ``tokens_in`` (B,L) [<BOS> w_1..w_n], ``targets`` (B,L) [w_1..w_n <EOS>] with <PAD> = 0
    beyond, ``tal`` (B,L,T) float gold token->step alignment, ``tal_mask`` (B,L) bool
    (tokens with an alignment), ``n_steps`` (B,), ``instr_id``, ``path_id`` (lists),
    ``synthetic`` (B,) bool (machine-made training text, e.g. path mixing: the speaker's tag),
    ``heading`` (B,T) float32 the agent's heading per step (the frame the items' views are in;
    the models never read it).
    """
    B = len(items)
    T = max(len(it["actions"]) for it in items)
    L = max(len(it["tokens"]) - 1 for it in items)
    n_steps = np.array([len(it["actions"]) for it in items])
    out: dict[str, Any] = {}
    for k in ("actions",) + FEATURE_KEYS:
        first = np.asarray(items[0][k])
        buf = np.zeros((B, T) + first.shape[1:], dtype=bool if k.endswith("mask") else np.float32)
        for b, it in enumerate(items):
            buf[b, : n_steps[b]] = it[k]
        out[k] = torch.from_numpy(buf)
    out["step_mask"] = torch.from_numpy(np.arange(T)[None, :] < n_steps[:, None])
    tok_in = np.full((B, L), PAD, np.int64)
    tgt = np.full((B, L), PAD, np.int64)
    span = np.full((B, L, 2), -1, np.int64)
    for b, it in enumerate(items):
        t = it["tokens"]
        n = len(t) - 1
        tok_in[b, :n], tgt[b, :n], span[b, :n] = t[:-1], t[1:], it["tal_span"]
    steps = np.arange(T)[None, None, :]
    tal = (steps >= span[..., :1]) & (steps <= span[..., 1:]) & (span[..., :1] >= 0)
    out.update(tokens_in=torch.from_numpy(tok_in), targets=torch.from_numpy(tgt),
               tal=torch.from_numpy(tal.astype(np.float32)), tal_mask=torch.from_numpy(span[..., 0] >= 0),
               n_steps=torch.from_numpy(n_steps), instr_id=[it["instr_id"] for it in items],
               path_id=[it["path_id"] for it in items],
               heading=torch.from_numpy(np.stack([np.pad(np.asarray(it["heading"], np.float32), (0, T - n))
                                                  for it, n in zip(items, n_steps)])),
               synthetic=torch.tensor([bool(it.get("synthetic", False)) for it in items]))
    return out


def random_batch(cfg, batch_size: int = 8, n_steps: int = 7, n_tokens: int = 80, seed: int = 0,
                 object_rate: float = 0.7, ragged: bool = False) -> dict[str, Any]:
    """A random batch shaped like R2R for ``cfg`` (a SpeakerConfig): benchmarks and tests.

    ``ragged`` gives each item its own number of steps (2..n_steps) and tokens (5..n_tokens).
    """
    rng = np.random.default_rng(seed)
    B, T, L, V, K = batch_size, n_steps, n_tokens, cfg.n_views, cfg.max_objects
    ns = rng.integers(2, T + 1, B) if ragged else np.full(B, T)
    nt = rng.integers(5, L + 1, B) if ragged else np.full(B, L)
    ns[0], nt[0] = T, L
    step_mask = np.arange(T)[None] < ns[:, None]
    f32 = lambda *s: rng.standard_normal(s, dtype=np.float32)  # noqa: E731
    obj_mask = (rng.random((B, T, V, K)) < object_rate) & step_mask[:, :, None, None]
    sem_mask = (rng.random((B, T, V)) < 0.8) & step_mask[:, :, None]
    heading = rng.uniform(-np.pi, np.pi, (B, T))
    elev = rng.uniform(-0.5, 0.5, (B, T))
    actions = np.stack([np.cos(elev), np.sin(elev), np.cos(heading), np.sin(heading)], -1).astype(np.float32)
    last = np.arange(T)[None] >= (ns[:, None] - 1)
    actions[last] = 0.0
    tokens = rng.integers(4, cfg.vocab_size, (B, L + 1))
    tokens[:, 0] = BOS
    pos = np.arange(L + 1)[None]
    tokens[pos == nt[:, None]] = EOS
    tokens[pos > nt[:, None]] = PAD
    span_start = rng.integers(0, ns[:, None], (B, L))
    span_end = np.minimum(span_start + rng.integers(0, 3, (B, L)), ns[:, None] - 1)
    steps = np.arange(T)[None, None]
    tal = (steps >= span_start[..., None]) & (steps <= span_end[..., None])
    tgt = tokens[:, 1:]
    tal_mask = (tgt != PAD) & (tgt != EOS)
    return {
        "actions": torch.from_numpy(actions * step_mask[..., None]),
        "step_mask": torch.from_numpy(step_mask),
        "views": torch.from_numpy(f32(B, T, V, cfg.view_dim) * step_mask[:, :, None, None]),
        "objects": torch.from_numpy(f32(B, T, V, K, cfg.obj_dim) * obj_mask[..., None]),
        "object_mask": torch.from_numpy(obj_mask),
        "view_sem": torch.from_numpy(f32(B, T, V, cfg.sem_dim) * sem_mask[..., None]),
        "view_sem_mask": torch.from_numpy(sem_mask),
        "room_sem": torch.from_numpy(f32(B, T, cfg.sem_dim) * step_mask[..., None]),
        "room_sem_mask": torch.from_numpy(step_mask.copy()),
        "tokens_in": torch.from_numpy(tokens[:, :-1].copy()),
        "targets": torch.from_numpy(tgt.copy()),
        "tal": torch.from_numpy((tal & tal_mask[..., None]).astype(np.float32)),
        "tal_mask": torch.from_numpy(tal_mask),
        "n_steps": torch.from_numpy(ns),
        "instr_id": [f"r{b}_0" for b in range(B)], "path_id": list(range(B)),
    }


@functools.lru_cache(maxsize=65536)
def _is_word(tok: str) -> bool:  # cached: called for every token of every instruction and sub-instruction
    return any(c.isalnum() for c in tok)


def _sub_of_words(words: Sequence[str], sub_tokens: Sequence[Sequence[str]]) -> np.ndarray:
    """Index of the sub-instruction each token of ``words`` (the instruction) belongs to.

    Word tokens are matched in order against the sub-instructions' word tokens (difflib, so
    words that a sub-instruction dropped or changed still get a neighbour's index);
    punctuation and unmatched words take the index of the previous word (the first ones that
    of the next)."""
    import difflib

    sub_words = [(w, k) for k, toks in enumerate(sub_tokens) for w in toks if _is_word(w)]
    out = np.full(len(words), -1, np.int64)
    w_idx = [i for i, w in enumerate(words) if _is_word(w)]
    a = [words[i] for i in w_idx]
    b = [w for w, _ in sub_words]
    if a == b:  # the common case: same words, only punctuation differs
        out[w_idx] = [k for _, k in sub_words]
    else:
        sm = difflib.SequenceMatcher(None, a, b, autojunk=False)
        for blk in sm.get_matching_blocks():
            for d in range(blk.size):
                out[w_idx[blk.a + d]] = sub_words[blk.b + d][1]
    known = out >= 0
    if not known.any():
        return np.zeros(len(words), np.int64)
    idx = np.where(known, np.arange(len(words)), -1)
    np.maximum.accumulate(idx, out=idx)                       # forward fill from the previous word
    first = int(np.argmax(known))
    idx[:first] = first                                       # leading tokens: the next word's
    return out[idx]
