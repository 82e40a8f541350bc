"""Room inference: a room label for every viewpoint from the objects visible from it.

Real R2R publishes Matterport region labels (``rooms/``) for the train, val_seen and test
houses only; val_unseen has none. The speakers' obj-in-room triple needs a room everywhere,
and from the *same* source in training and evaluation, so this module infers one.

Features of a viewpoint (all from tables the pipeline already has):

- **bag of classes**: the classes of the detections of its 36 views (``vocab`` = the
  ``mpcat40`` column, 40 coarse Matterport classes, or ``class_name``, the clean category;
  classes seen fewer than ``min_count`` times on training viewpoints are dropped), weighted by
  ``weight``: ``objects`` = log(1 + distinct objects of the class; an object seen in several
  views counts once where the table has ``object_id``, else every box counts), ``area`` =
  log(1 + the class's summed box area in view units), ``binary`` = present or not; plus
  log(1 + objects) in all. A third of R2R viewpoints list no object at all (REVERIE stops at
  2 m), so:
- **neighbours** (``hops``): the mean bag of the graph neighbours (1 hop), and the mean of that
  over the neighbours again (2 hops), concatenated;
- **graph geometry** (``graph``): log(1 + degree), the largest and the mean |elevation| of the
  viewpoint's edges and their mean length; a stairs viewpoint has steep edges whatever its
  objects.

Models: multinomial logistic regression (standardised features, L2 ``l2`` on the weights,
full-batch Adam from zero for ``iters`` steps: deterministic, no sampling) or multinomial
naive Bayes over the non-negative bag features (Laplace ``alpha`` = 1).

Splits of the labelled viewpoints (:func:`label_splits`): ``val_seen`` = labelled viewpoints
on a val_seen path; ``train`` = the other labelled viewpoints of the houses train paths use;
``test`` = labelled viewpoints of houses no imported split uses (R2R test); a labelled
viewpoint of a val_unseen house is ``val_unseen``. Only ``train`` labels are ever fitted.

Published rooms (:func:`infer_rooms`). A house whose labels trained the model would get rooms
better than any unseen house gets; the speakers would then train on better rooms than they are
evaluated with. So every viewpoint of a training house gets its room from the model fitted on
the *other* training houses (``folds`` scan folds, cross-fitting), and every other viewpoint
from the model fitted on all training viewpoints: the rooms the speakers see have the same
error rate in every split (with a single training house there is no other house: it gets the full
model's rooms, and quality.json has no cross-fitted figure). ``source`` = ``inferred``; with ``use_labels`` the published label
replaces the inference where one exists (``source`` = ``label``).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from itertools import product

import numpy as np
import pandas as pd

from pipeline.errors import InputError, require_columns

TABLE_COLUMNS = ["scan", "viewpoint", "room", "source", "probability", "label", "split"]
VOCABS = ("mpcat40", "class_name")
WEIGHTS = ("objects", "area", "binary")
MODELS = ("logreg", "naive_bayes")
VIEW_AREA = 640.0 * 480.0  # R2R view, pixels: box areas in view units


@dataclass(frozen=True)
class RoomConfig:
    """Features and model of :func:`infer_rooms` (module docstring)."""

    # defaults: the setting chosen on R2R val_seen (bench/bench_rooms.py --select)
    vocab: str = "mpcat40"
    weight: str = "area"
    hops: int = 1
    graph: bool = True
    model: str = "logreg"
    l2: float = 0.1
    min_count: int = 10
    iters: int = 300
    lr: float = 0.05
    folds: int = 5

    def __post_init__(self):
        for name, allowed in (("vocab", VOCABS), ("weight", WEIGHTS), ("model", MODELS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"RoomConfig.{name}: one of {allowed}, got {getattr(self, name)!r}")
        if self.hops not in (0, 1, 2):
            raise ValueError(f"RoomConfig.hops: 0, 1 or 2, got {self.hops}")
        if self.folds < 2:
            raise ValueError(f"RoomConfig.folds: at least 2, got {self.folds}")
        if self.l2 < 0 or self.iters < 1 or self.min_count < 1:
            raise ValueError(f"RoomConfig: l2 >= 0, iters >= 1, min_count >= 1, got {self}")


# ----------------------------------------------------------------------------- splits

def label_splits(viewpoints: pd.DataFrame, paths: pd.DataFrame) -> np.ndarray:
    """Per viewpoint row: which split its label belongs to (module docstring); ``""`` where the
    viewpoint has no label. ``paths``: (split, scan, path) of the imported splits."""
    require_columns(viewpoints, ["scan", "viewpoint", "room"], "viewpoints")
    require_columns(paths, ["split", "scan", "path"], "paths")
    key = _keys(viewpoints)
    labelled = viewpoints["room"].notna().to_numpy() & (viewpoints["room"].astype(str) != "nan").to_numpy()
    scans_of = {s: set(g) for s, g in paths.groupby("split")["scan"]}
    vs = paths[paths["split"] == "val_seen"]
    on_val_seen = pd.Index(key).isin(_path_keys(vs)) if len(vs) else np.zeros(len(key), bool)
    scan = viewpoints["scan"].to_numpy()
    in_train = pd.Index(scan).isin(sorted(scans_of.get("train", set())))
    in_unseen = pd.Index(scan).isin(sorted(scans_of.get("val_unseen", set())))
    used = pd.Index(scan).isin(sorted(set(paths["scan"])))
    out = np.full(len(key), "", dtype=object)
    out[labelled & ~used] = "test"
    out[labelled & in_unseen & ~in_train] = "val_unseen"
    out[labelled & in_train] = "train"
    out[labelled & on_val_seen] = "val_seen"  # val_seen paths run through train houses: held out
    return out


def _keys(df: pd.DataFrame, scan="scan", vp="viewpoint") -> np.ndarray:
    return (df[scan].astype(str) + "_" + df[vp].astype(str)).to_numpy(dtype=object)


def _path_keys(paths: pd.DataFrame) -> np.ndarray:
    e = paths[["scan", "path"]].explode("path")
    return np.unique(_keys(e, vp="path"))


# ----------------------------------------------------------------------------- features

def class_bag(keys: np.ndarray, detections: pd.DataFrame, cfg: RoomConfig, fit_rows: np.ndarray
              ) -> tuple[np.ndarray, list[str]]:
    """(n_viewpoints, n_classes + 1) bag of classes (module docstring) and the class names; the
    vocabulary is the classes seen at least ``min_count`` times on ``fit_rows`` (row indices)."""
    require_columns(detections, ["scan", "viewpoint", "view", cfg.vocab], "detections")
    det = detections
    row = pd.Index(keys).get_indexer(_keys(det))
    if "object_id" in det.columns:
        obj = det["object_id"].astype(str).to_numpy(dtype=object)
    else:  # no object identity across views: every box is an object
        obj = (det["view"].astype(str) + "/" + det.index.astype(str)).to_numpy(dtype=object)
    if "area" in det.columns:
        area = det["area"].to_numpy(np.float64)
    else:
        require_columns(det, ["x1", "y1", "x2", "y2"], "detections")
        area = ((det["x2"] - det["x1"]) * (det["y2"] - det["y1"])).to_numpy(np.float64)
    ok = row >= 0  # detections of viewpoints outside ``keys`` (e.g. not included) are not features
    cls = det[cfg.vocab].astype(str).to_numpy(dtype=object)[ok]
    row, obj, area = row[ok], obj[ok], area[ok] / VIEW_AREA
    names, code = np.unique(cls, return_inverse=True)
    # distinct (viewpoint, object) pairs: an object in several views counts once
    pair = pd.DataFrame({"row": row, "obj": obj}).duplicated().to_numpy()
    fit = np.isin(row, fit_rows)
    counts = np.bincount(code[fit & ~pair], minlength=len(names))
    keep = counts >= cfg.min_count
    vocab = [str(n) for n in names[keep]]
    col = np.cumsum(keep) - 1
    sel = keep[code]
    n = len(keys)
    flat = row[sel] * len(vocab) + col[code[sel]]
    if cfg.weight == "area":
        X = np.bincount(flat, weights=area[sel], minlength=n * len(vocab))
    else:
        X = np.bincount(flat[~pair[sel]], minlength=n * len(vocab)).astype(np.float64)
    X = X.reshape(n, len(vocab))
    total = np.bincount(row[~pair], minlength=n).astype(np.float64)
    X = (X > 0).astype(np.float64) if cfg.weight == "binary" else np.log1p(X)
    return np.concatenate([X, np.log1p(total)[:, None]], axis=1), vocab + ["__n_objects__"]


def _edge_index(keys: np.ndarray, edges: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    require_columns(edges, ["scan", "src", "dst"], "edges")
    idx = pd.Index(keys)
    a = idx.get_indexer(_keys(edges, vp="src"))
    b = idx.get_indexer(_keys(edges, vp="dst"))
    ok = (a >= 0) & (b >= 0)
    return a[ok], b[ok], ok


def neighbour_mean(X: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean of ``X`` over each row's graph neighbours (edges a -> b); zeros for an isolated row."""
    out = np.zeros_like(X)
    np.add.at(out, a, X[b])
    deg = np.bincount(a, minlength=len(X)).astype(np.float64)
    return out / np.maximum(deg, 1.0)[:, None]


def graph_features(keys: np.ndarray, edges: pd.DataFrame) -> np.ndarray:
    """(n, 4): log(1 + degree), max and mean |edge elevation| (rad), mean edge length (m)."""
    a, b, ok = _edge_index(keys, edges)
    n = len(keys)
    deg = np.bincount(a, minlength=n).astype(np.float64)
    elev = np.abs(edges["elevation"].to_numpy(np.float64)[ok]) if "elevation" in edges.columns else np.zeros(len(a))
    dist = edges["distance"].to_numpy(np.float64)[ok] if "distance" in edges.columns else np.zeros(len(a))
    emax = np.zeros(n)
    np.maximum.at(emax, a, elev)
    d = np.maximum(deg, 1.0)
    return np.stack([np.log1p(deg), emax, np.bincount(a, elev, n) / d, np.bincount(a, dist, n) / d], axis=1)


def build_features(keys, detections, edges, cfg: RoomConfig, fit_rows) -> tuple[np.ndarray, list[str]]:
    """The full feature matrix of :class:`RoomConfig` for the viewpoints ``keys``; column names."""
    X, names = class_bag(keys, detections, cfg, fit_rows)
    a, b, _ = _edge_index(keys, edges)
    parts, cols, H = [X], list(names), X
    for h in range(1, cfg.hops + 1):
        H = neighbour_mean(H, a, b)
        parts.append(H)
        cols += [f"{c}@{h}" for c in names]
    if cfg.graph:
        parts.append(graph_features(keys, edges))
        cols += ["log_degree", "max_abs_elevation", "mean_abs_elevation", "mean_edge_length"]
    return np.concatenate(parts, axis=1), cols


def _bag_width(cols: list[str]) -> int:
    """Non-negative count-like columns (for naive Bayes): the bag and its neighbour means."""
    return sum(not c.startswith(("log_degree", "max_abs", "mean_abs", "mean_edge")) for c in cols)


# ----------------------------------------------------------------------------- models

class SoftmaxRegression:
    """Multinomial logistic regression, full-batch Adam from zero weights (deterministic)."""

    def __init__(self, l2: float, iters: int, lr: float):
        self.l2, self.iters, self.lr = l2, iters, lr

    def fit(self, X: np.ndarray, y: np.ndarray, n_classes: int) -> "SoftmaxRegression":
        self.mu = X.mean(0)
        self.sd = X.std(0) + 1e-6  # a constant column stays 0 after scaling
        Z = self._design(X)  # float32: half the time of float64 at the same accuracy here
        Y = np.eye(n_classes, dtype=np.float32)[y]
        W = np.zeros((Z.shape[1], n_classes), np.float32)
        m, v = np.zeros_like(W), np.zeros_like(W)
        b1, b2 = 0.9, 0.999
        for t in range(1, self.iters + 1):
            G = Z.T @ (_softmax(Z @ W) - Y) / len(Z)
            G[:-1] += self.l2 * W[:-1]  # the bias row is not shrunk
            m = b1 * m + (1 - b1) * G
            v = b2 * v + (1 - b2) * G * G
            W -= self.lr * (m / (1 - b1 ** t)) / (np.sqrt(v / (1 - b2 ** t)) + 1e-8)
        self.W = W
        return self

    def _design(self, X):
        return np.concatenate([(X - self.mu) / self.sd, np.ones((len(X), 1))], axis=1).astype(np.float32)

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        return _softmax(self._design(X) @ self.W)


class NaiveBayes:
    """Multinomial naive Bayes over non-negative features (Laplace smoothing ``alpha``)."""

    def __init__(self, width: int, alpha: float = 1.0):
        self.width, self.alpha = width, alpha

    def fit(self, X, y, n_classes):
        X = X[:, : self.width]
        prior = np.bincount(y, minlength=n_classes) + 1.0
        self.log_prior = np.log(prior / prior.sum())
        cnt = np.stack([X[y == k].sum(0) for k in range(n_classes)]) + self.alpha
        self.log_lik = np.log(cnt / cnt.sum(1, keepdims=True))
        return self

    def predict_proba(self, X):
        return _softmax(X[:, : self.width] @ self.log_lik.T + self.log_prior)


def _softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(1, keepdims=True)


def make_model(cfg: RoomConfig, cols: list[str]):
    if cfg.model == "naive_bayes":
        return NaiveBayes(_bag_width(cols))
    return SoftmaxRegression(cfg.l2, cfg.iters, cfg.lr)


# ----------------------------------------------------------------------------- inference

def scan_folds(scans: np.ndarray, folds: int) -> np.ndarray:
    """Fold of each row: the rank of its scan among the sorted training scans, modulo ``folds``."""
    uniq = np.unique(scans)
    return np.searchsorted(uniq, scans) % min(folds, len(uniq))


@dataclass
class Prepared:
    """Everything :func:`fit_predict` needs, computed once per feature setting."""

    keys: np.ndarray
    scans: np.ndarray
    X: np.ndarray
    cols: list[str]
    y: np.ndarray  # class index, -1 where unlabelled
    split: np.ndarray
    rooms: list[str]


def has_training_labels(viewpoints: pd.DataFrame, paths: pd.DataFrame) -> bool:
    """Whether any viewpoint of a train house has a room label (a dataset without ``rooms/`` has none)."""
    return bool((label_splits(viewpoints, paths) == "train").any())


def empty_table() -> pd.DataFrame:
    return pd.DataFrame({c: pd.Series(dtype="float64" if c == "probability" else "object") for c in TABLE_COLUMNS})


def prepare(viewpoints, edges, detections, paths, cfg: RoomConfig) -> Prepared:
    """Labels, splits and features of every viewpoint of ``viewpoints`` (included ones only
    where the table has ``included``: the simulator never stands anywhere else)."""
    vp = viewpoints
    if "included" in vp.columns:
        vp = vp[vp["included"].astype(bool)]
    vp = vp.reset_index(drop=True)
    split = label_splits(vp, paths)
    train = np.flatnonzero(split == "train")
    if len(train) == 0:
        raise InputError(viewpoints.attrs.get("source", "viewpoints"), None, "room",
                         "room labels on viewpoints of the train houses (rooms/ of the data directory)",
                         "none")
    lab = vp["room"].astype(str).to_numpy(dtype=object)
    rooms = sorted(set(lab[train]))
    pos = {r: i for i, r in enumerate(rooms)}
    # a label of a class no training viewpoint has cannot be predicted: counted, kept as -2
    y = np.array([pos.get(r, -2) if s else -1 for r, s in zip(lab, split)], np.int64)
    keys = _keys(vp)
    X, cols = build_features(keys, detections, edges, cfg, train)
    return Prepared(keys, vp["scan"].to_numpy(dtype=object), X, cols, y, split, rooms)


def fit_predict(p: Prepared, cfg: RoomConfig) -> tuple[np.ndarray, np.ndarray]:
    """(P_full, P_cross): class probabilities of every viewpoint from the model fitted on all
    training viewpoints, and from the model fitted on the training houses of the other folds
    (rows of non-training houses: NaN)."""
    train = np.flatnonzero(p.split == "train")
    K = len(p.rooms)
    full = make_model(cfg, p.cols).fit(p.X[train], p.y[train], K).predict_proba(p.X).astype(np.float64)
    cross = np.full(full.shape, np.nan)
    train_scans = np.unique(p.scans[train])
    if len(train_scans) < 2:  # one training house: no other house to fit its rooms on
        return full, cross
    house = pd.Index(p.scans).isin(train_scans)
    fold_of = scan_folds(p.scans[house], cfg.folds)
    rows = np.flatnonzero(house)
    tr_fold = scan_folds(p.scans[train], cfg.folds)
    for f in np.unique(fold_of):
        fit = train[tr_fold != f]
        m = make_model(cfg, p.cols).fit(p.X[fit], p.y[fit], K)
        out = rows[fold_of == f]
        cross[out] = m.predict_proba(p.X[out])
    return full, cross


def accuracy(P: np.ndarray, y: np.ndarray, mask: np.ndarray) -> float:
    m = mask & (y >= -2)
    return float((P[m].argmax(1) == y[m]).mean()) if m.any() else float("nan")


def published(p: Prepared, full: np.ndarray, cross: np.ndarray) -> np.ndarray:
    """The probabilities a viewpoint's published room comes from: cross-fitted in training
    houses, the full model elsewhere."""
    return np.where(np.isnan(cross[:, :1]), full, cross)


def evaluate(p: Prepared, full: np.ndarray, cross: np.ndarray) -> dict:
    """Accuracy per split of the full model, the cross-fitted one (training houses) and the
    published rooms, against the training-majority baseline."""
    train = p.split == "train"
    maj = int(np.bincount(p.y[train], minlength=len(p.rooms)).argmax())
    pub = published(p, full, cross)
    out = {"majority_class": p.rooms[maj], "splits": {}}
    for s in ("train", "val_seen", "test", "val_unseen"):
        m = p.split == s
        if not m.any():
            continue
        lab = m & (p.y >= -2)
        e = {"labelled": int(m.sum()), "baseline_accuracy": float((p.y[lab] == maj).mean()),
             "accuracy": accuracy(full, p.y, m), "published_accuracy": accuracy(pub, p.y, m),
             "unknown_label_class": int((p.y[m] == -2).sum())}
        if not np.isnan(cross[m]).all():
            e["cross_fitted_accuracy"] = accuracy(np.nan_to_num(cross, nan=0.0), p.y, m)
        out["splits"][s] = e
    return out


def per_class(p: Prepared, P: np.ndarray, split: str) -> list[dict]:
    """Recall and precision per room on one split's labels."""
    m = (p.split == split) & (p.y >= 0)
    pred, y = P[m].argmax(1), p.y[m]
    rows = []
    for k, r in enumerate(p.rooms):
        tp = int(((pred == k) & (y == k)).sum())
        rows.append({"room": r, "n": int((y == k).sum()), "predicted": int((pred == k).sum()),
                     "recall": tp / max(int((y == k).sum()), 1), "precision": tp / max(int((pred == k).sum()), 1)})
    return rows


def room_table(p: Prepared, viewpoints: pd.DataFrame, full, cross, use_labels: bool) -> pd.DataFrame:
    """The published (scan, viewpoint, room, source, probability, label, split) table: one row
    per included viewpoint."""
    P = published(p, full, cross)
    k = P.argmax(1)
    vp = viewpoints
    if "included" in vp.columns:
        vp = vp[vp["included"].astype(bool)]
    vp = vp.reset_index(drop=True)
    label = vp["room"].where(p.split != "", None).astype(object)
    t = pd.DataFrame({"scan": vp["scan"].astype(str), "viewpoint": vp["viewpoint"].astype(str),
                      "room": np.asarray(p.rooms, dtype=object)[k], "source": "inferred",
                      "probability": P[np.arange(len(P)), k].astype(np.float64),
                      "label": label.where(label.notna(), None), "split": p.split.astype(str)})
    if use_labels:
        has = t["label"].notna().to_numpy()
        t.loc[has, "room"] = t.loc[has, "label"]
        t.loc[has, "source"] = "label"
        t.loc[has, "probability"] = 1.0
    return t[TABLE_COLUMNS]


def feature_grid(base: RoomConfig) -> list[RoomConfig]:
    """The candidate features and models chosen among on val_seen (:func:`select`, first round)."""
    out = [replace(base, vocab=vocab, weight=weight, hops=hops, graph=graph, model="logreg")
           for vocab, weight, hops, graph in product(VOCABS, WEIGHTS[:2], (0, 1, 2), (False, True))]
    out += [replace(base, vocab=vocab, weight="objects", hops=h, graph=False, model="naive_bayes")
            for vocab in VOCABS for h in (0, 1)]
    return out


L2_GRID = (1e-3, 1e-2, 1e-1, 1.0)


def select(viewpoints, edges, detections, paths, candidates: list[RoomConfig], l2s=L2_GRID,
           progress=None) -> tuple[RoomConfig, list[dict]]:
    """Two rounds on val_seen: every candidate at its own ``l2``, then the best logistic
    regression's features at each of ``l2s``. The score is the val_seen accuracy of the
    cross-fitted models (rooms of houses the model did not train on, as the published rooms of
    val_seen are); ties: the earlier (simpler) candidate. Returns the choice and every tried
    setting's figures (val_seen only: test labels take no part in the choice)."""
    rows, cache = [], {}
    best, best_acc = None, -1.0

    def run(c):
        nonlocal best, best_acc
        fkey = (c.vocab, c.weight, c.hops, c.graph, c.min_count)
        if fkey not in cache:
            cache[fkey] = prepare(viewpoints, edges, detections, paths, c)
        p = cache[fkey]
        vs = p.split == "val_seen"
        full, cross = fit_predict(p, c)
        acc = accuracy(np.nan_to_num(cross, nan=0.0), p.y, vs)
        rows.append({**asdict(c), "val_seen_cross_fitted": acc, "val_seen_full": accuracy(full, p.y, vs),
                     "features": p.X.shape[1]})
        if acc > best_acc + 1e-12:
            best, best_acc = c, acc
        if progress:
            progress(len(rows), len(candidates) + len(l2s), f"room candidates ({acc:.3f})")

    for c in candidates:
        run(c)
    lr_rows = [r for r in rows if r["model"] == "logreg"]
    if lr_rows:
        top = max(lr_rows, key=lambda r: r["val_seen_cross_fitted"])
        base = RoomConfig(**{k: top[k] for k in asdict(best)})
        for l2 in l2s:
            if l2 != base.l2:
                run(replace(base, l2=l2))
    return best, rows


def infer_rooms(viewpoints, edges, detections, paths, cfg: RoomConfig, use_labels: bool = False
                ) -> tuple[pd.DataFrame, dict]:
    """The room table (:func:`room_table`) and its quality: accuracy per split against the
    training-majority baseline, per-room figures on test, coverage per split."""
    p = prepare(viewpoints, edges, detections, paths, cfg)
    full, cross = fit_predict(p, cfg)
    t = room_table(p, viewpoints, full, cross, use_labels)
    q = evaluate(p, full, cross)
    q["config"] = asdict(cfg)
    q["rooms"] = p.rooms
    q["features"] = len(p.cols)
    q["per_room_test"] = per_class(p, full, "test") if (p.split == "test").any() else []
    cov = {}
    vp_split = _viewpoint_splits(t, paths)
    has_obj = pd.Index(p.keys).isin(_keys(detections))
    for s, m in vp_split.items():
        cov[s] = {"viewpoints": int(m.sum()), "labelled": int((t["label"].notna().to_numpy() & m).sum()),
                  "with_objects": int((has_obj & m).sum()),
                  "from_label": int(((t["source"] == "label").to_numpy() & m).sum()),
                  "inferred": int(((t["source"] == "inferred").to_numpy() & m).sum())}
    q["coverage"] = cov
    return t, q


def _viewpoint_splits(t: pd.DataFrame, paths: pd.DataFrame) -> dict[str, np.ndarray]:
    """Per R2R split: the viewpoints on its paths; ``houses_without_paths``: the rest of the
    houses no imported split uses (R2R test)."""
    keys = _keys(t)
    out = {}
    for s, g in paths.groupby("split", sort=True):
        out[str(s)] = pd.Index(keys).isin(_path_keys(g))
    out["houses_without_paths"] = ~t["scan"].isin(paths["scan"].unique()).to_numpy()
    out["all"] = np.ones(len(t), bool)
    return out
