"""Numbers published in the paper (shared/paper/SAS.tex), transcribed as printed (x100 scale).

Every row carries the label the report prints beside it, so a published figure is never
mistaken for one this pipeline produced. The paper's visual input differs from most runs
of this pipeline (ResNet-152 ImageNet features and a Visual Genome Faster R-CNN), which the
label says.

The paper's table "Spatial and Semantic referrals" (counts of objects, action phrases and
non-stopwords per method) and the paragraph discussing it are withheld from the copy in
shared/paper: no published referral numbers exist here and none are made up.
"""
from __future__ import annotations

import pandas as pd

PAPER = "SAS.tex"
PAPER_METRICS = ("SPICE", "CIDEr", "METEOR", "ROUGE-L", "BLEU-4")  # column order of Tables 1 and 3
R4R_PAPER_METRICS = ("SPICE", "CIDEr", "METEOR", "ROUGE-L")        # Table 2 has no BLEU


def label(table: int) -> str:
    return f"published (paper Table {table}, with ResNet-152 + VG detector)"


# Table 1 (tab:r2rinstruction): R2R ValSeen then ValUnseen, SPICE CIDEr METEOR ROUGE BLEU-4.
_T1 = {
    "Speaker-Follower": ((22.1, 43.7, 23.0, 49.5, 28.3), (18.9, 37.9, 21.7, 48.0, 26.3)),
    "EnvDrop": ((24.3, 47.8, 24.5, 49.6, 27.7), (21.8, 41.7, 23.6, 49.0, 27.1)),
    "CCC": ((23.1, 54.3, 23.6, 49.3, 28.7), (21.4, 46.1, 23.1, 47.7, 27.2)),
    "LANA": ((25.6, 53.3, 24.5, 50.3, 31.4), (22.6, 45.7, 23.8, 49.8, 29.8)),
    "SAS_TF (paper)": ((27.9, 53.1, 28.3, 54.9, 30.2), (22.2, 44.9, 26.3, 55.4, 30.2)),
    "SAS_ARL+TF (paper)": ((28.1, 51.6, 29.7, 56.8, 31.4), (24.8, 43.5, 25.7, 56.5, 33.8)),
}
# Table 2 (tab:r4rinstruction): R4R ValSeen then ValUnseen, SPICE CIDEr METEOR ROUGE.
_T2 = {
    "Speaker-Follower": ((16.4, 9.9, 21.3, 45.3), (20.7, 13.9, 17.2, 35.9)),
    "EnvDrop": ((20.9, 21.6, 24.5, 47.3), (21.8, 20.0, 18.7, 36.3)),
    "CCC": ((21.9, 24.5, 25.2, 48.0), (23.3, 20.6, 19.3, 36.5)),
    "LANA": ((24.5, 28.7, 26.1, 48.4), (26.2, 23.1, 20.0, 37.6)),
    "SAS_TF (paper)": ((25.8, 26.5, 27.6, 50.1), (27.4, 21.7, 21.1, 38.4)),
    "SAS_ARL+TF (paper)": ((26.2, 22.3, 28.9, 50.3), (28.1, 22.5, 22.8, 39.2)),
}
# Table 3 (tab:abalation-r2r), R2R ValUnseen: id -> (SPICE, CIDEr, METEOR, ROUGE, BLEU-4).
_T3 = {
    "#1": (22.5, 38.0, 23.9, 48.3, 26.2),
    "#2": (22.8, 39.1, 23.9, 49.5, 27.3),
    "#3": (21.2, 39.9, 23.6, 50.1, 27.8),
    "#4": (22.1, 40.4, 24.1, 53.2, 28.6),
    "#5": (22.2, 44.9, 26.3, 55.4, 30.2),
    "#6": (24.3, 42.9, 26.3, 54.4, 30.3),
    "#7": (24.8, 43.5, 25.7, 56.5, 33.8),
}
# What each ablation row trains (paper text: #1 student forcing, #2 teacher forcing, then
# path mixing (PM), temporal alignment loss (TAL) and ARL with a CNN or GRU reward model).
ABLATION_CONFIG = {
    "#1": {"training": "SF", "PM": False, "TAL": False, "reward": None},
    "#2": {"training": "TF", "PM": False, "TAL": False, "reward": None},
    "#3": {"training": "TF", "PM": True, "TAL": False, "reward": None},
    "#4": {"training": "TF", "PM": False, "TAL": True, "reward": None},
    "#5": {"training": "TF", "PM": True, "TAL": True, "reward": None},
    "#6": {"training": "TF", "PM": True, "TAL": True, "reward": "CNN"},
    "#7": {"training": "TF", "PM": True, "TAL": True, "reward": "GRU"},
}
ABLATION_SPLIT = "val_unseen"

# Section "Path Mixing": 162k pairs, 5-20 m paths, 7.27 views, 14.4 m mean, about 82 words.
PATH_MIXING = {"pairs": 162_000, "views_per_trajectory": 7.27, "mean_path_length_m": 14.4,
               "words_per_instruction": 82.0, "min_path_length_m": 5.0, "max_path_length_m": 20.0}
PATH_MIXING_LABEL = "published (paper section Path Mixing)"

# google-research/r4r README figures for R4R val_seen (as cited by tests/test_r4r.py).
R4R_COUNTS = {"val_seen": {"total_paths": 115, "total_instructions": 1035,
                           "avg_path_length_steps": 12.2173913043}}
R4R_COUNTS_LABEL = "published (google-research/r4r README, R4R val_seen)"

WITHHELD_REFERRAL = ("The paper's table \"Spatial and Semantic referrals\" (counts of objects, action phrases "
                     "and non-stopwords per method, R2R ValUnseen) is withheld from the copy of the paper this "
                     "pipeline ships (shared/paper/SAS.tex), so no published reference row is shown here; only "
                     "this run's counts are.")


def published_scores() -> pd.DataFrame:
    """All published score cells: table, method, split, metric, value (x100, as printed), label."""
    rows = []
    for table, data, metrics in ((1, _T1, PAPER_METRICS), (2, _T2, R4R_PAPER_METRICS)):
        for method, per_split in data.items():
            for split, values in zip(("val_seen", "val_unseen"), per_split):
                rows += [(table, method, split, m, v, label(table)) for m, v in zip(metrics, values)]
    for aid, values in _T3.items():
        rows += [(3, aid, ABLATION_SPLIT, m, v, label(3)) for m, v in zip(PAPER_METRICS, values)]
    return pd.DataFrame(rows, columns=["table", "method", "split", "metric", "value", "label"])
