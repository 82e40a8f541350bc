"""Stage 12 — TrainARL: adversarial reward learning from the TrainSpeaker checkpoint.

``arl_<reward>/`` (reward = cnn | gru): ``best.pt`` (speaker-format checkpoint, so Generate
loads it like any speaker), ``arl_last.pt`` (policy + reward model + optimisers + RNG state),
``arl_log.parquet`` (rewards on human / sampled instructions, policy / baseline / reward
losses, validation metrics), ``arl_curve.png``, ``summary.json``. Checkpoints live in
``.work/`` while it runs: killing it and rerunning the stage resumes.
"""
from __future__ import annotations

import dataclasses
import shutil

import luigi

from model import arl as model_arl
from model import reward as model_reward
from dag.stage import Stage, dataset
from tasks.speaker import (VARIANTS, SpeakerData, TrainSpeaker, set_torch_threads, speaker_requires,
                           torch_threads_param)


class TrainARL(Stage):
    stage = "arl"
    code = (model_arl, model_reward)
    reward = luigi.ChoiceParameter(choices=["cnn", "gru"], default="cnn")
    base = luigi.Parameter(default="sas", description="TrainSpeaker variant to fine-tune")
    profile = luigi.ChoiceParameter(choices=["cpu", "paper"], default="cpu")
    iterations = luigi.IntParameter(default=400)
    alternate_every = luigi.IntParameter(default=100, description="switch policy/reward training every N iterations")
    batch_size = luigi.IntParameter(default=8)
    policy_lr = luigi.FloatParameter(default=1e-4)
    reward_lr = luigi.FloatParameter(default=5e-4)
    tf_weight = luigi.FloatParameter(default=1.0, description="weight of the teacher-forcing loss mixed in")
    val_every = luigi.IntParameter(default=200)
    val_max_paths = luigi.IntParameter(default=120)
    seed = luigi.IntParameter(default=0)
    threads = torch_threads_param()

    def stage_dir(self):
        return dataset().dataset_dir() / f"arl_{self.reward}"

    def requires(self):
        return {**speaker_requires(with_pm=VARIANTS[self.base].get("use_pm", False)),
                "speaker": TrainSpeaker(variant=self.base)}

    def config(self) -> model_arl.ARLConfig:
        base = model_arl.ARLConfig.paper(arch=self.reward) if self.profile == "paper" else model_arl.ARLConfig(
            reward=model_reward.RewardConfig(arch=self.reward))
        kw = dict(iterations=self.iterations, alternate_every=self.alternate_every, batch_size=self.batch_size,
                  policy_lr=self.policy_lr, reward_lr=self.reward_lr, tf_weight=self.tf_weight,
                  val_every=self.val_every, val_max_paths=self.val_max_paths, seed=self.seed)
        return base.replace(**({} if self.profile == "paper" else kw))

    def work_dir(self):
        return dataset().dataset_dir() / ".work" / f"arl_{self.reward}-{self.fingerprint()[:16]}"

    def build(self, out):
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
        val = {s: data.dataset([s], vocab, s) for s in ("val_seen", "val_unseen") if (data.paths.split == s).any()}
        res = model_arl.train_arl(self.config(), ckpt, train, val, self.work_dir(),
                                  progress=lambda it, total, rec: self.progress(it, total, "iterations"))
        shutil.copy2(res["speaker_checkpoint"], out.path("best.pt"))
        shutil.copy2(res["last_checkpoint"], out.path("arl_last.pt"))
        if res.get("plot"):
            shutil.copy2(res["plot"], out.path("arl_curve.png"))
        out.write_parquet("arl_log.parquet", res["log"])
        out.write_json("summary.json", {"reward": self.reward, "base": self.base, "config": dataclasses.asdict(self.config()),
                                        "best_metric": res["best_metric"], "best_value": res["best_value"],
                                        "best_iteration": res["best_iteration"], "resumed_from": res["resumed_from"],
                                        "glove_hits": res.get("glove_hits")})

    def run(self):
        super().run()
        shutil.rmtree(self.work_dir(), ignore_errors=True)

