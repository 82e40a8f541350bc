"""Small speaker datasets from real FGR2R val_seen paths with random view features, shared by
the training tests (tests/test_train.py, tests/test_checkpoints.py)."""
from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def fgr2r_houses(pick_scans, dims: dict) -> dict:
    """FGR2R val_seen paths and instructions of the houses ``pick_scans(paths) -> [scan, ...]``
    chooses, their graphs, and random features of ``dims`` for every path viewpoint."""
    if not (DATA / "FGR2R" / "FGR2R_val_seen.json").exists():
        pytest.skip("shared data absent")
    from model.data import ArrayFeatureProvider
    from pipeline.dataset.connectivity import read_connectivity
    from pipeline.dataset.r2r_json import read_fgr2r

    paths, instr = read_fgr2r(DATA / "FGR2R" / "FGR2R_val_seen.json", "val_seen")
    scans = pick_scans(paths)
    paths = paths[paths["scan"].isin(scans)].reset_index(drop=True)
    instr = instr[instr["path_id"].isin(paths["path_id"])].reset_index(drop=True)
    viewpoints, edges = read_connectivity(DATA / "connectivity", scans=scans)
    keys = sorted({(s, v) for s, p in zip(paths["scan"], paths["path"]) for v in p})
    return {"paths": paths, "instr": instr, "viewpoints": viewpoints, "edges": edges,
            "provider": ArrayFeatureProvider.random(keys, dims, seed=0)}


def fgr2r_speaker_data(pick_scans, dims: dict, n_val_paths: int, max_len: int) -> dict:
    """{"train", "val"} SpeakerDatasets (val = the first ``n_val_paths`` paths) and what they are
    built from (:func:`fgr2r_houses`)."""
    from model.data import SpeakerDataset
    from model.instruction_vocab import Vocab

    h = fgr2r_houses(pick_scans, dims)
    paths, instr, viewpoints, edges, provider = h["paths"], h["instr"], h["viewpoints"], h["edges"], h["provider"]
    vocab = Vocab.build(instr["text"], min_count=2)
    val_paths = paths["path_id"].unique()[:n_val_paths]
    tr_i, va_i = instr[~instr["path_id"].isin(val_paths)], instr[instr["path_id"].isin(val_paths)]

    def mk(i, name):
        return SpeakerDataset(paths, i, edges, viewpoints, provider, vocab, max_len=max_len, name=name)

    return {"train": mk(tr_i, "train"), "val": mk(va_i, "val_seen"), "vocab": vocab, "provider": provider,
            "paths": paths, "instr": instr, "edges": edges, "viewpoints": viewpoints}
