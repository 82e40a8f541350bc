"""Stage 11 — TrainSpeaker (Generate, stage 13, is in tasks/generate.py).

A *variant* names one model configuration (``VARIANTS``): the SAS speaker, the baselines and
the paper's ablation rows. Every variant is one ``TrainSpeaker(variant=...)`` task with its own
directory ``train_<variant>_seed<n>/``: ``best.pt`` (model + vocabulary + configs), ``last.pt``,
``train_log.parquet``, ``learning_curve.png``, ``summary.json``. Training checkpoints live in
``.work/train_<variant>_seed<n>-<fingerprint>/`` while the stage runs, so killing it and running the
stage again resumes from the last checkpoint (same fingerprint = same configuration); the
work directory is removed once the stage's artifacts are committed.

Tunables: ``[TrainSpeaker]`` holds every TrainConfig and SpeakerConfig field; a field left
unset takes the value of the ``profile`` (``cpu``: ``SpeakerConfig.cpu()`` /
``TrainConfig.cpu()``, sized for the embedded DAG on 2 cores; ``paper``: ``.paper()``, the
paper's sizes and schedule; both in model/config.py). A variant's own settings (e.g. the
baseline's ``arch``) override both.
"""
from __future__ import annotations

import dataclasses
import shutil

import luigi
import pandas as pd

from model import config as model_config
from dag.stage import Stage, dataset
from tasks.torch_params import (amp_param, checked_val_splits, device_fingerprint, device_param, set_torch_threads,
                                 torch_threads_param, val_splits_param)

# variant -> overrides of TrainConfig / SpeakerConfig fields, plus "use_pm" (train on path-mixing pairs)
def _sas(**kw) -> dict:
    """A SAS-architecture variant: the paper's decoder unless it says otherwise."""
    return {"arch": "sas", "decoder_objects": False, **kw}


VARIANTS: dict[str, dict] = {
    # SAS_TF, the paper's model: teacher forcing, LM + ULS + TAL, path-mixing data (ablation #5)
    "sas": _sas(use_pm=True, use_tal=True, use_uls=True),
    # our extension: the decoder also attends over the path's single objects (docs/DECISIONS.md)
    "sas_objattn": _sas(use_pm=True, use_tal=True, use_uls=True, decoder_objects=True),
    # baselines (views + actions only), trained with the LM loss on R2R-style data
    "speaker_follower": {"arch": "speaker_follower", "use_pm": False, "use_tal": False, "use_uls": False},
    "envdrop": {"arch": "envdrop", "use_pm": False, "use_tal": False, "use_uls": False},
    # the paper's ablation table (#6/#7 are ARL fine-tunes of #5 = "sas")
    "abl1_sf": _sas(forcing="student", use_pm=False, use_tal=False),
    "abl2_tf": _sas(use_pm=False, use_tal=False),
    "abl3_pm": _sas(use_pm=True, use_tal=False),
    "abl4_tal": _sas(use_pm=False, use_tal=True),
    # input ablations of SAS
    "sas_no_structural": _sas(use_pm=True, use_structural=False),
    "sas_no_semantic": _sas(use_pm=True, use_semantic=False),
    "sas_no_room": _sas(use_pm=True, use_room=False),
    # rooms dropped for half of the training items: for data whose test houses have no room labels
    "sas_room_drop": _sas(use_pm=True, room_dropout=0.5),
    # objective ablations of SAS (the paper's table has no row without ULS)
    "sas_no_uls": _sas(use_pm=True, use_tal=True, use_uls=False),
    # the SAS encoder with the baselines' objective and data: isolates the architecture
    "sas_lm_only": _sas(use_pm=False, use_tal=False, use_uls=False),
}
ABLATION = {"#1": "abl1_sf", "#2": "abl2_tf", "#3": "abl3_pm", "#4": "abl4_tal", "#5": "sas"}

_DIM_FIELDS = {"vocab_size", "n_views", "view_dim", "angle_dim", "obj_dim", "obj_geo_dim", "max_objects",
               "sem_dim", "action_dim", "pad_id", "unk_id", "bos_id", "eos_id"}
_OPTIONAL = {bool: luigi.OptionalBoolParameter, int: luigi.OptionalIntParameter,
             float: luigi.OptionalFloatParameter, str: luigi.OptionalParameter}


def _config_params() -> dict:
    """One optional luigi parameter per TrainConfig/SpeakerConfig field (None = profile default)."""
    params = {}
    for cls in (model_config.TrainConfig, model_config.SpeakerConfig):
        for f in dataclasses.fields(cls):
            # seed is a stage parameter of its own (a DAG dimension: one stage per seed)
            if f.name in _DIM_FIELDS or f.name in params or f.name in ("betas", "seed"):
                continue
            typ = type(f.default) if f.default is not None else int
            params[f.name] = _OPTIONAL.get(typ, luigi.OptionalParameter)(default=None)
    return params


def evaluation_splits(paths: pd.DataFrame) -> list[str]:
    return [s for s in ("val_seen", "val_unseen", "test") if (paths["split"] == s).any()]


class SpeakerData:
    """Tables and features for one variant: train set (+ path mixing), val sets, eval sets."""

    def __init__(self, task: "Stage", use_pm: bool, use_structural: bool, use_semantic: bool,
                 extra: tuple[pd.DataFrame, pd.DataFrame] | None = None):
        from model import artifacts as model_artifacts

        d = task.input_dirs()
        self.viewpoints = pd.read_parquet(d["import"] / "viewpoints.parquet")
        self.edges = pd.read_parquet(d["import"] / "edges.parquet")
        paths = pd.read_parquet(d["import"] / "paths.parquet")
        ins = pd.read_parquet(d["align"] / "instructions.parquet")
        parts_p, parts_i = [paths], [ins]
        if use_pm and "mix" in d:
            parts_p.append(pd.read_parquet(d["mix"] / "paths.parquet"))
            parts_i.append(pd.read_parquet(d["mix"] / "instructions.parquet"))
        if "r4r" in d:
            parts_p.append(pd.read_parquet(d["r4r"] / "paths.parquet"))
            parts_i.append(pd.read_parquet(d["r4r"] / "instructions.parquet"))
        if extra is not None:  # e.g. augmentation paths to generate for
            parts_p.append(extra[0])
            parts_i.append(extra[1])
        cols_p = ["split", "path_id", "scan", "path", "heading", "distance"]
        cols_i = ["split", "instr_id", "path_id", "text", "sub_instructions", "chunk_view"]
        self.paths = pd.concat([p[cols_p] for p in parts_p], ignore_index=True)
        self.instructions = pd.concat([i[cols_i] for i in parts_i], ignore_index=True)
        keys = {(s, v) for s, p in zip(self.paths.scan, self.paths.path) for v in p}
        train_keys = {(s, v) for s, p, sp in zip(self.paths.scan, self.paths.path, self.paths.split)
                      if sp == "train" for v in p}
        self.provider = model_artifacts.ArtifactFeatureProvider(
            keys, d["features"] / "features.h5",
            objects3d=d["objects"] / "objects3d.parquet" if "objects" in d else None,
            roi_h5=d["boxes"] / "roi_features.h5" if "boxes" in d else None,
            view_sem_h5=d["triples"] / "view_sem.h5" if "triples" in d else None,
            room_sem_h5=d["triples"] / "room_sem.h5" if "triples" in d else None,
            fit_keys=train_keys, use_objects=use_structural, use_semantic=use_semantic)

    def dataset(self, splits: list[str], vocab, name: str, max_steps: int = 40, max_len: int = 80):
        from model import data as model_data

        p = self.paths[self.paths.split.isin(splits)]
        i = self.instructions[self.instructions.split.isin(splits)]
        return model_data.SpeakerDataset(p, i, self.edges, self.viewpoints, self.provider, vocab,
                                         max_steps=max_steps, max_len=max_len, name=name)


def speaker_requires(with_pm: bool = True, with_objects: bool = True) -> dict:
    """The inputs of a speaker stage. ``with_objects``: the SAS architecture's detections, lifted
    objects and triples; the view-only baselines train without them (and so start before the
    detector has finished)."""
    from tasks.derived_paths import DeriveR4R, MixPaths
    from tasks.dataset import ImportDataset
    from tasks.knowledge import KnowledgeTriples
    from tasks.language import AlignSubInstructions
    from tasks.perception import ViewFeatures

    reqs = {"import": ImportDataset(), "align": AlignSubInstructions(), "features": ViewFeatures(),
            "r4r": DeriveR4R()}
    if with_pm:
        reqs["mix"] = MixPaths()
    if not with_objects:
        return reqs
    from tasks.perception import LiftBoxes, PrecomputeBoxes

    reqs["triples"] = KnowledgeTriples()

    # objects: lifted detections on the embedded world, REVERIE's objects on real R2R
    reqs["objects"] = LiftBoxes()
    reqs["boxes"] = PrecomputeBoxes()
    return reqs


class TrainSpeaker(Stage):
    """Train one speaker variant (teacher forcing by default; student forcing for ablation #1)."""

    stage = "train"
    source_exclude = ("VARIANTS", "ABLATION")  # this variant's entry is in fingerprint_extra
    variant = luigi.ChoiceParameter(choices=list(VARIANTS), default="sas")
    profile = luigi.ChoiceParameter(choices=["cpu", "paper"], default="cpu")
    min_word_count = luigi.IntParameter(default=5, description="R2R vocabulary: words seen >= 5 times in train")
    seed = luigi.IntParameter(default=0, description="training seed (initial weights, batch order, dropout); "
                                                     "Score trains one speaker per seed of its `seeds`")
    variant_settings = luigi.DictParameter(
        default={}, significant=False,  # only this variant's entry is fingerprinted (fingerprint_extra)
        description="a profile's fields for single variants, {variant: {field: value}}: over the "
                    "[TrainSpeaker] fields, under the variant's own VARIANTS entry")
    val_splits = val_splits_param()
    threads = torch_threads_param()
    device = device_param()
    amp = amp_param()
    locals().update(_config_params())

    @property
    def priority(self) -> int:
        # Longest first, so two workers never leave one training running alone at the end: SAS
        # trains ~1.7x as long as the baselines, and seed 0 goes first because ARL waits on it.
        return 20 + (10 if self.uses_objects() else 0) - min(int(self.seed), 9)

    def stage_dir(self):
        return dataset().dataset_dir() / f"train_{self.variant}_seed{self.seed}"

    def overrides(self) -> dict:
        return VARIANTS[self.variant]

    def profile_settings(self) -> dict:
        """This variant's entry of ``variant_settings``, checked against the variants and fields."""
        vs = {k: dict(v) for k, v in dict(self.variant_settings).items()}
        unknown = sorted(set(vs) - set(VARIANTS))
        if unknown:
            raise ValueError(f"[TrainSpeaker] variant_settings: {unknown} are not variants (known: {sorted(VARIANTS)})")
        mine = vs.get(self.variant, {})
        fields = {f.name for cls in (model_config.TrainConfig, model_config.SpeakerConfig)
                  for f in dataclasses.fields(cls)} - _DIM_FIELDS - {"seed"}
        bad = sorted(set(mine) - fields)
        if bad:
            raise ValueError(f"[TrainSpeaker] variant_settings[{self.variant!r}]: {bad} are fields of neither "
                             f"TrainConfig nor SpeakerConfig")
        clash = sorted(k for k in mine if k in self.overrides() and self.overrides()[k] != mine[k])
        if clash:
            raise ValueError(f"[TrainSpeaker] variant_settings[{self.variant!r}]: {clash} contradict the "
                             f"variant's own entry in VARIANTS ({ {k: self.overrides()[k] for k in clash} })")
        return mine

    def fingerprint_extra(self) -> dict:
        extra = {"variant_overrides": self.overrides(), **device_fingerprint(self)}
        if self.profile_settings():  # only when set: variants without profile settings keep their fingerprints
            extra["variant_settings"] = self.profile_settings()
        return extra

    def requires(self):
        return speaker_requires(with_pm=self.overrides().get("use_pm", False), with_objects=self.uses_objects())

    def uses_objects(self) -> bool:
        """Whether this speaker reads objects (the SAS architecture does, the baselines do not)."""
        return self.configs()[1].arch == "sas"

    def configs(self) -> tuple[model_config.TrainConfig, model_config.SpeakerConfig]:
        ov = self.overrides()
        arch = ov.get("arch", self.arch or "sas")
        if self.profile == "paper":
            tc, mc = model_config.TrainConfig.paper(), model_config.SpeakerConfig.paper(arch=arch)
        else:  # the profiles live beside each other in model/config.py
            tc, mc = model_config.TrainConfig.cpu(), model_config.SpeakerConfig.cpu(arch=arch)
        set_t = {f.name: getattr(self, f.name) for f in dataclasses.fields(tc)
                 if hasattr(self, f.name) and getattr(self, f.name) is not None}
        set_m = {f.name: getattr(self, f.name) for f in dataclasses.fields(mc)
                 if hasattr(self, f.name) and getattr(self, f.name) is not None}
        # a profile's settings for this variant win over its [TrainSpeaker] settings, and the
        # variant's own entry wins over both: it is what the variant is (sas_no_room has no rooms
        # whatever the profile says)
        ov = {**self.profile_settings(), **ov}
        tc = tc.replace(**{**set_t, **{k: v for k, v in ov.items() if k in {f.name for f in dataclasses.fields(tc)}},
                           "seed": self.seed})
        mc = mc.replace(**{**set_m, **{k: v for k, v in ov.items() if k in {f.name for f in dataclasses.fields(mc)}}})
        return tc, mc

    def work_dir(self):
        return dataset().dataset_dir() / ".work" / f"train_{self.variant}_seed{self.seed}-{self.fingerprint()[:16]}"

    def datasets(self, mc: model_config.SpeakerConfig, val_splits=None):
        """(SpeakerData, vocabulary, train dataset, {val split: dataset}) for the speaker ``mc``:
        the vocabulary from R2R train, the path-mixing items in train when the variant uses them,
        a dataset for each of ``val_splits`` (default: the stage's) the tree has.
        ``bench/probe_training.py`` trains on the same, with val_seen alone."""
        from model import instruction_vocab as model_vocab

        use_pm = self.overrides().get("use_pm", False)
        data = SpeakerData(self, use_pm=use_pm, use_structural=mc.use_structural and mc.arch == "sas",
                           use_semantic=(mc.use_semantic or mc.use_room) and mc.arch == "sas")
        texts = data.instructions[data.instructions.split == "train"].text
        vocab = model_vocab.Vocab.build(texts, min_count=self.min_word_count)
        train = data.dataset(["train"] + (["pm"] if use_pm else []), vocab, "train")
        splits = checked_val_splits("TrainSpeaker", self.val_splits if val_splits is None else val_splits)
        val = {s: data.dataset([s], vocab, s) for s in splits if (data.paths.split == s).any()}
        return data, vocab, train, val

    def build(self, out):
        from model import train as model_train

        set_torch_threads(self.threads)
        tc, mc = self.configs()
        data, vocab, train, val = self.datasets(mc)
        work = self.work_dir()
        res = model_train.train_speaker(tc, mc, train, val, work,
                                        progress=lambda it, total, rec: self.progress(it, total, "iterations"),
                                        device=self.device, amp=self.amp)
        for name in ("best.pt", "last.pt", "learning_curve.png"):
            shutil.copy2(work / name, out.path(name))
        out.write_parquet("train_log.parquet", res.train_log)
        out.write_json("summary.json", {
            "variant": self.variant, "profile": self.profile, "train_config": tc.to_dict(),
            "model_config": res.model_cfg.to_dict(), "parameters": int(sum(p.numel() for p in res.model.parameters())),
            "vocab_size": len(vocab), "train_items": len(train), "n_truncated": int(train.n_truncated),
            "best_metric": res.best_metric, "best_value": res.best_value, "best_iteration": res.best_iteration,
            "resumed_from": res.resumed_from, "provider_has": data.provider.has, "dims": data.provider.dims})
