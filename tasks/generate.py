"""Stage 13 — Generate: one instruction per path of every evaluation split.

``Generate(variant=..., seed=...)`` decodes with a trained speaker (a TrainSpeaker variant, or
``arl_cnn`` / ``arl_gru``) every path of val_seen, val_unseen, test where present and the R4R
val splits into ``generate_<variant>_seed<n>/generations.parquet`` (model, seed, split, path_id,
instr_id, decoding, text).
"""
from __future__ import annotations

import luigi
import pandas as pd

from dag.stage import Stage, dataset
from tasks.speaker import SpeakerData, TrainSpeaker, evaluation_splits, speaker_requires
from tasks.torch_params import amp_param, device_fingerprint, device_param, set_torch_threads, torch_threads_param


def eval_data(task: Stage, mc, extra: tuple[pd.DataFrame, pd.DataFrame] | None = None) -> SpeakerData:
    """The tables and features a trained speaker ``mc`` decodes from: no path mixing (decoding
    reads no training items); the objects, triples and rooms only for the SAS architecture."""
    sas = mc.arch == "sas"
    return SpeakerData(task, use_pm=False, use_structural=mc.use_structural and sas,
                       use_semantic=(mc.use_semantic or mc.use_room) and sas, extra=extra)


class Generate(Stage):
    """Decode one instruction per path of every evaluation split with a trained speaker."""

    stage = "generate"
    source_exclude = ("VARIANTS", "ABLATION")  # the variant's overrides reach it via TrainSpeaker's fingerprint
    variant = luigi.Parameter(default="sas", description="a TrainSpeaker variant, or 'arl_cnn' / 'arl_gru'")
    seed = luigi.IntParameter(default=0, description="the TrainSpeaker seed to decode with (ARL variants: 0 only, "
                                                     "the fine-tune of the seed-0 speaker)")
    decoding = luigi.ChoiceParameter(choices=["greedy", "beam"], default="greedy")
    beam_width = luigi.IntParameter(default=5)
    length_penalty = luigi.FloatParameter(default=1.0, description="beam score = logp / length^penalty")
    max_len = luigi.IntParameter(default=80)
    batch_size = luigi.IntParameter(default=32)
    threads = torch_threads_param()
    device = device_param()
    amp = amp_param()

    def stage_dir(self):
        return dataset().dataset_dir() / f"generate_{self.variant}_seed{self.seed}"

    def fingerprint_extra(self) -> dict:
        return device_fingerprint(self)

    def model_task(self):
        if self.variant.startswith("arl_"):
            from tasks.arl import TrainARL

            if self.seed != 0:
                raise ValueError(f"[Generate] variant {self.variant!r} with seed {self.seed}: ARL fine-tunes the "
                                 f"seed-0 speaker only (docs/DECISIONS.md, seeds)")
            return TrainARL(reward=self.variant[4:])
        return TrainSpeaker(variant=self.variant, seed=self.seed)

    def requires(self):
        model = self.model_task()
        return {**speaker_requires(with_pm=False, with_objects=model.uses_objects()), "model": model}

    def build(self, out):
        from model import decode as model_decode
        from model import train as model_train
        from model.device import resolve

        set_torch_threads(self.threads)
        ckpt = self.input_dirs()["model"] / "best.pt"
        model, vocab, mc = model_train.load_speaker(ckpt)
        model = model.to(resolve(self.device))
        data = eval_data(self, mc)
        splits = evaluation_splits(data.paths) + sorted(s for s in data.paths.split.unique() if s.startswith("r4r_"))
        frames = []
        for n, split in enumerate(splits):
            ds = data.dataset([split], vocab, split)
            g = model_decode.generate(model, ds, vocab, self.decoding, self.batch_size, self.max_len,
                                      self.beam_width, self.length_penalty, amp=self.amp)
            frames.append(g.assign(model=self.variant, seed=self.seed, split=split))
            self.progress(n + 1, len(splits), f"decoded {split}")
        gen = pd.concat(frames, ignore_index=True)[["model", "seed", "split", "path_id", "instr_id", "decoding", "text"]]
        out.write_parquet("generations.parquet", gen)
        out.write_json("summary.json", {"checkpoint": str(ckpt), "splits": {s: int((gen.split == s).sum()) for s in splits},
                                        "empty": int((gen.text.str.len() == 0).sum())})
