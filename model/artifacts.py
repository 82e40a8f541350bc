"""Feature provider over the pipeline's artifacts (the perception and knowledge stages).

Implements the provider contract of :mod:`model.data` from:
- ``view_features/features.h5``: {scan}_{viewpoint} -> (36, Dv) view features (the last
  ``angle_dim`` columns are the R2R angle features);
- ``boxes/roi_features.h5`` + ``lift/objects3d.parquet`` (optional): per view the top-K
  detections' ROI features, reduced by PCA (fitted on the *training* viewpoints only) to
  ``roi_dim``, joined with the geometric part [cx, cy, log(1 + size), distance / 5] — the
  paper's structural encoding E_so; log size and distance / 5 keep the scales O(1);
- ``triples/view_sem.h5`` and ``triples/room_sem.h5`` (optional): semantic encodings E_sm.
Missing optional parts give zero arrays with false masks (the "blind" R2R case), so the same
model code runs on every dataset; ``dims`` says what is present.
Only the viewpoints asked for at construction are loaded (R2R has 10,800 viewpoints).
"""
from __future__ import annotations

import functools
from pathlib import Path
from typing import Iterable

import h5py
import numpy as np
import pandas as pd

from pipeline.errors import InputError

GEO = 4  # cx, cy, log1p(size), distance / 5


def _key(scan, vp) -> str:
    return f"{scan}_{vp}"


@functools.lru_cache(maxsize=None)
def _zeros(shape, dtype) -> np.ndarray:
    """One read-only zero array per shape: what every viewpoint without objects or encodings serves
    (SpeakerDataset keeps each viewpoint's arrays, so a fresh zero array per viewpoint would add up)."""
    a = np.zeros(shape, dtype)
    a.setflags(write=False)
    return a


class ArtifactFeatureProvider:
    name = "ArtifactFeatureProvider"

    def __init__(self, keys: Iterable[tuple[str, str]], features_h5: Path, *, objects3d: Path | None = None,
                 roi_h5: Path | None = None, view_sem_h5: Path | None = None, room_sem_h5: Path | None = None,
                 max_objects: int = 6, roi_dim: int = 64, fit_keys: Iterable[tuple[str, str]] | None = None,
                 angle_dim: int = 128, use_objects: bool = True, use_semantic: bool = True):
        self.keys = sorted({(str(s), str(v)) for s, v in keys})
        self.files = {"features": features_h5, "objects3d": objects3d, "roi": roi_h5, "view_sem": view_sem_h5,
                      "room_sem": room_sem_h5}
        self._views = self._load_h5(features_h5, self.keys, required=True)
        dv = next(iter(self._views.values())).shape[1] if self._views else 0
        self.K = max_objects
        self._objects: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        do = 0
        if use_objects and objects3d is not None and roi_h5 is not None:
            do = self._load_objects(Path(objects3d), Path(roi_h5), roi_dim, set(fit_keys or self.keys))
        self._view_sem = self._load_h5(view_sem_h5, self.keys) if use_semantic and view_sem_h5 else {}
        self._room_sem = self._load_h5(room_sem_h5, self.keys) if use_semantic and room_sem_h5 else {}
        sem = 0
        for d in (self._view_sem, self._room_sem):
            if d:
                sem = next(iter(d.values())).shape[-1]
        self._dims = {"n_views": 36, "view": dv, "max_objects": self.K, "object": max(do, GEO),
                      "sem": max(sem, 3), "angle": min(angle_dim, dv), "object_geo": GEO}
        self.has = {"objects": bool(self._objects), "view_sem": bool(self._view_sem),
                    "room_sem": bool(self._room_sem)}

    @property
    def dims(self) -> dict[str, int]:
        return dict(self._dims)

    @staticmethod
    def _load_h5(path, keys, required=False) -> dict[str, np.ndarray]:
        if path is None:
            return {}
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: feature file not found")
        out = {}
        with h5py.File(path, "r") as f:
            for s, v in keys:
                k = _key(s, v)
                if k in f:
                    out[k] = f[k][()].astype(np.float32)
                elif required:
                    raise InputError(str(path), k, "dataset", "features for every viewpoint on a path", "missing")
        return out

    def _load_objects(self, objects3d: Path, roi_h5: Path, roi_dim: int, fit_keys: set) -> int:
        o = pd.read_parquet(objects3d)
        want = {_key(s, v) for s, v in self.keys}
        o = o.assign(_k=o["scan"].astype(str) + "_" + o["viewpoint"].astype(str))
        o = o[o["_k"].isin(want) & o["valid"]].sort_values(["_k", "view", "score"], ascending=[True, True, False])
        o = o.groupby(["_k", "view"], sort=False).head(self.K)
        roi = {}
        with h5py.File(roi_h5, "r") as f:
            for k in o["_k"].unique():
                if k not in f:
                    raise InputError(str(roi_h5), k, "dataset", "ROI features of this viewpoint's detections", "missing")
                roi[k] = f[k][()]
        # ROI rows are stored per viewpoint in detections order; objects3d carries that row index
        rows = np.concatenate([roi[k][r] for k, r in o.groupby("_k", sort=False)["roi_row"]]) if len(o) else \
            np.zeros((0, 1), np.float32)
        fit = o["_k"].isin([_key(s, v) for s, v in fit_keys]).to_numpy() if len(o) else np.zeros(0, bool)
        if len(rows) and roi_dim:
            X = rows[fit] if fit.sum() >= roi_dim else rows
            mu = X.mean(0)
            _, _, vt = np.linalg.svd(X - mu, full_matrices=False)  # deterministic PCA
            W = vt[:roi_dim].T
            red = (rows - mu) @ W
            red /= (red[fit].std() if fit.any() else red.std()) + 1e-6
        else:
            red = rows
        geo = np.stack([o["cx"], o["cy"], np.log1p(o["size"]), o["distance"] / 5.0], 1).astype(np.float32)
        enc = np.concatenate([red.astype(np.float32), geo], 1)
        slot = o.groupby(["_k", "view"], sort=False).cumcount().to_numpy()
        for k, idx in o.groupby("_k", sort=False).indices.items():
            arr = np.zeros((36, self.K, enc.shape[1]), np.float32)
            mask = np.zeros((36, self.K), bool)
            views = o["view"].to_numpy()[idx]
            arr[views, slot[idx]] = enc[idx]
            mask[views, slot[idx]] = True
            self._objects[k] = (arr, mask)
        return enc.shape[1]

    def get(self, scan: str, viewpoint: str) -> dict[str, np.ndarray]:
        k = _key(scan, viewpoint)
        if k not in self._views:
            raise InputError(str(self.files["features"]), k, None, "features for this viewpoint", "not loaded")
        d = self._dims
        obj, omask = self._objects.get(k, (None, None))
        if obj is None:
            obj, omask = _zeros((36, self.K, d["object"]), np.float32), _zeros((36, self.K), bool)
        vs = self._view_sem.get(k)
        rs = self._room_sem.get(k)
        vs_mask = np.abs(vs).sum(1) > 0 if vs is not None else _zeros(36, bool)
        rs_mask = np.asarray(bool(np.abs(rs).sum() > 0)) if rs is not None else np.asarray(False)
        return {"views": self._views[k], "objects": obj, "object_mask": omask,
                "view_sem": vs if vs is not None else _zeros((36, d["sem"]), np.float32), "view_sem_mask": vs_mask,
                "room_sem": rs if rs is not None else _zeros(d["sem"], np.float32), "room_sem_mask": rs_mask}
