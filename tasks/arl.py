"""Stage 12 — TrainARL: adversarial reward learning from the TrainSpeaker checkpoint.

``arl_<reward>/`` (reward = cnn | gru): ``best.pt`` (speaker-format checkpoint, so Generate
loads it like any speaker), ``arl_last.pt`` (policy + reward model + optimisers + RNG state),
``arl_log.parquet`` (rewards on human / sampled instructions, policy / baseline / reward
losses, validation metrics), ``arl_curve.png``, ``summary.json``. Checkpoints live in
``.work/`` while it runs: killing it and rerunning the stage resumes.
"""
from __future__ import annotations

import shutil

import luigi

from dag.stage import Stage, dataset
from tasks.speaker import VARIANTS, SpeakerData, TrainSpeaker, speaker_requires
from tasks.torch_params import (amp_param, checked_val_splits, device_fingerprint, device_param, set_torch_threads,
                                 torch_threads_param, val_splits_param)


# ARLConfig fields a user may set for this stage; unset (None) takes the profile's value
TUNABLE = {"iterations": int, "alternate_every": int, "batch_size": int, "policy_lr": float, "reward_lr": float,
           "pg_weight": float, "tf_weight": float, "reward_pretrain": int, "reward_pretrain_target": float,
           "val_every": int, "val_max_paths": int, "val_beam_width": int, "val_length_penalty": float, "seed": int}
_OPTIONAL = {int: luigi.OptionalIntParameter, float: luigi.OptionalFloatParameter}
_HELP = {"alternate_every": "switch policy/reward training every N iterations",
         "pg_weight": "weight of the policy-gradient (adversarial) term",
         "tf_weight": "weight of the teacher-forcing loss mixed in",
         "reward_pretrain": "at most this many reward-only iterations before the first policy phase",
         "reward_pretrain_target": "the pre-training stops once the held-out (val_seen) reward accuracy reaches this",
         "val_beam_width": "validation BLEU-4 / CIDEr (checkpoint selection) from beam search of this width; 1: greedy",
         "val_length_penalty": "the beam's length penalty in validation (as [Generate] length_penalty)"}


class TrainARL(Stage):
    """ARL fine-tuning of a TrainSpeaker variant with a CNN or GRU reward model.

    ``profile`` picks the defaults (``cpu``: :meth:`model.arl.ARLConfig.cpu`, sized for the
    embedded DAG; ``paper``: :meth:`model.arl.ARLConfig.paper`); every other parameter, when set, overrides the
    profile's value under either profile, and unset takes it."""

    stage = "arl"
    reward = luigi.ChoiceParameter(choices=["cnn", "gru"], default="cnn")
    base = luigi.Parameter(default="sas", description="TrainSpeaker variant to fine-tune")
    profile = luigi.ChoiceParameter(choices=["cpu", "paper"], default="cpu")
    locals().update({k: _OPTIONAL[t](default=None, description=_HELP.get(k, "")) for k, t in TUNABLE.items()})
    val_splits = val_splits_param()
    threads = torch_threads_param()
    device = device_param()
    amp = amp_param()
    priority = 25  # after SAS's trainings, which it waits on, before the baselines' (TrainSpeaker.priority)

    def stage_dir(self):
        return dataset().dataset_dir() / f"arl_{self.reward}"

    def fingerprint_extra(self) -> dict:
        return device_fingerprint(self)

    def requires(self):
        return {**speaker_requires(with_pm=VARIANTS[self.base].get("use_pm", False),
                                   with_objects=self.uses_objects()), "speaker": TrainSpeaker(variant=self.base)}

    def uses_objects(self) -> bool:
        return TrainSpeaker(variant=self.base).uses_objects()

    def config(self) -> model_arl.ARLConfig:
        from model import arl as model_arl

        if self.profile == "paper":
            base = model_arl.ARLConfig.paper(arch=self.reward)
        else:  # the profiles live beside each other in model/arl.py
            base = model_arl.ARLConfig.cpu(arch=self.reward)
        return base.replace(**{k: getattr(self, k) for k in TUNABLE if getattr(self, k) is not None})

    def work_dir(self):
        return dataset().dataset_dir() / ".work" / f"arl_{self.reward}-{self.fingerprint()[:16]}"

    def build(self, out):
        from model import arl as model_arl

        from model import train as model_train

        set_torch_threads(self.threads)
        d = self.input_dirs()
        ckpt = d["speaker"] / "best.pt"
        _, vocab, mc = model_train.load_speaker(ckpt)
        data = SpeakerData(self, use_pm=VARIANTS[self.base].get("use_pm", False),
                           use_structural=mc.use_structural and mc.arch == "sas",
                           use_semantic=(mc.use_semantic or mc.use_room) and mc.arch == "sas")
        splits = ["train"] + (["pm"] if VARIANTS[self.base].get("use_pm") else [])
        train = data.dataset(splits, vocab, "train")
        val = {s: data.dataset([s], vocab, s) for s in checked_val_splits("TrainARL", self.val_splits)
               if (data.paths.split == s).any()}
        res = model_arl.train_arl(self.config(), ckpt, train, val, self.work_dir(),
                                  progress=lambda it, total, rec: self.progress(it, total, "iterations"),
                                  device=self.device, amp=self.amp)
        shutil.copy2(res["speaker_checkpoint"], out.path("best.pt"))
        shutil.copy2(res["last_checkpoint"], out.path("arl_last.pt"))
        if res.get("plot"):
            shutil.copy2(res["plot"], out.path("arl_curve.png"))
        out.write_parquet("arl_log.parquet", res["log"])
        out.write_json("summary.json", {"reward": self.reward, "base": self.base, "profile": self.profile,
                                        "config": self.config().to_dict(), "best_metric": res["best_metric"],
                                        "best_value": res["best_value"], "best_iteration": res["best_iteration"],
                                        "pretrain": res["pretrain"], "sample_max_len": res["sample_max_len"],
                                        "resumed_from": res["resumed_from"], "glove_hits": res.get("glove_hits")})
