"""Configuration dataclasses for the speaker models and their training.

`SpeakerConfig` holds every dimension and switch of a speaker (SAS and the two baselines);
`TrainConfig` holds everything the training loop needs. Both round-trip through JSON
(:class:`pipeline.config.Config`), because they are stored inside every checkpoint and
compared on resume.

Profiles (the ``profile`` parameter of TrainSpeaker picks one; ARL's are beside
:class:`model.arl.ARLConfig`):

* ``SpeakerConfig.cpu()`` / ``TrainConfig.cpu()`` - the ``cpu`` profile: sized for the whole
  embedded DAG on 2 cores (1,200 iterations of hidden-128 speakers);
* ``SpeakerConfig.paper()``      - the paper's SAS, its sizes and its formula: 14.36M
  parameters (paper: 14.3M); our additions (``pano_norm``, ``tag_synthetic``,
  ``decoder_objects``) off, each one override away;
* ``SpeakerConfig.paper("speaker_follower" | "envdrop")`` - the baselines at the sizes
  of their papers (hidden 512);
* ``TrainConfig.paper()``        - AdamW, lr 5e-4, batch 8, 100k iterations, 2:1:1 losses;
* ``SpeakerConfig()`` / ``TrainConfig()`` - the smallest sizes, for unit tests and benches.

A switch is a field only where it is a choice between the paper and our addition
(``pano_norm``, ``tag_synthetic``, ``decoder_objects``) or what a variant of
``tasks/speaker.py`` varies (the ablations' inputs, objectives and data). The readings the
paper leaves open and we settled by measuring (docs/DECISIONS.md) are code, not switches:
the step attention's values are the action states (``c_w = alpha_w h^a``, as printed),
BiLSTM_VA reads the fused h~, the view attention's query is h^a_t, the fixed view affinity
is the uniform 3x3 neighbourhood.

How the paper's sizes are read. Hidden 512: LSTM_v, f_cs, the gates and the decoder LSTM.
QKV 768: every scaled-dot attention (D_k = 768 in the scaling). GloVe 300 word embeddings,
2176-d views (ResNet 2048 + 128 angle), K = 6 objects of 2048 + 4, 3 x 300 semantics.
"The two-layer BiLSTM" is read as the encoder's two BiLSTMs, BiLSTM_A then BiLSTM_VA,
one layer each, 512 outputs (2 x 256) so that the decoder starts from BiLSTM_VA's final
state as is. Reading "BiLSTM 768" as BiLSTM outputs of 768 gives 17.4M parameters (one
layer each) to 20.9M (BiLSTM_A two layers), far from the paper's 14.3M, so 768 is used for
the attention sizes only. Every size is a field: ``SpeakerConfig.paper(enc_hidden=768,
enc_layers=2)`` builds the other reading.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from pipeline.config import Config

ARCHS = ("sas", "speaker_follower", "envdrop")


@dataclass(frozen=True)
class SpeakerConfig(Config):
    """Every dimension and switch of a speaker.

    Feature dims (``n_views``, ``view_dim``, ``obj_dim``, ``max_objects``, ``sem_dim``) must
    match the feature provider: use :meth:`with_dims` with ``provider.dims``.
    """

    arch: str = "sas"                 # "sas" | "speaker_follower" | "envdrop"
    vocab_size: int = 992             # R2R train: 988 words + <PAD> <UNK> <BOS> <EOS>
    # --- input features (from the provider) ---
    n_views: int = 36                 # 3 elevations x 12 headings, index = 12 * row + heading step
    view_dim: int = 64                # f_c: image feature + trailing angle feature
    angle_dim: int = 8                # trailing part of f_c that is geometry (never feature-dropped)
    obj_dim: int = 20                 # E_so: ROI feature + [cx, cy, size, distance]
    obj_geo_dim: int = 4              # trailing geometric part of E_so (never feature-dropped)
    max_objects: int = 4              # K objects per view
    sem_dim: int = 30                 # 3 * GloVe dim (obj; rel; obj) and (obj; in; room)
    action_dim: int = 4               # E_a = [cos e, sin e, cos h, sin h]
    # --- sizes ---
    action_emb: int = 16              # action embedding fed to BiLSTM_A
    word_emb: int = 32
    hidden: int = 64                  # LSTM_v, f_cs, gates, decoder LSTM
    enc_hidden: int = 64              # BiLSTM output (both directions together)
    enc_layers: int = 2               # layers of BiLSTM_A
    va_layers: int = 1                # layers of BiLSTM_VA
    qkv: int = 64                     # query/key/value size of the scaled-dot attentions
    # --- SAS switches ---
    affinity: str = "fixed"           # view-patch affinity f_p: "fixed" (the uniform 3x3 grid neighbourhood)
                                      # | "learnt" (36 x 36 logits initialised to it)
    tag_synthetic: bool = True        # a learnt start-state tag on synthetic (path-mixing) items, never used
                                      # when generating: tagged augmentation (Caswell et al. 2019), see speaker.py
    pano_norm: str = "layer"          # norm of the panoramic context c before the tanh gate g_t: "layer"
                                      # (LayerNorm) | "batch" (standardised over the batch's steps; the R2R
                                      # profile) | "none" (the paper's formula as printed; see speaker.py)
    object_pool: str = "mean"         # pooling of a view's objects into E_so: "mean" | "max"
    use_structural: bool = True       # E_so (objects) in f_cs
    use_semantic: bool = True         # E_sm (per-view obj-rel-obj triple) in f_cs
    use_room: bool = True             # obj-in-room encoding joined per step
    fuse_action: bool = True          # SAS only: the step's own action state h^a_t also enters the fuse,
                                      # h~ = tanh(W[c_w ; h^v_t ; h^a_t]); c_w mixes every step's h^a, so
                                      # without it a step does not know its own move. Our addition
                                      # (docs/DECISIONS.md); False = the paper's formula (the paper profile)
    va_residual: bool = False         # SAS only: the decoder's memory is h^va + h~ (a residual around BiLSTM_VA),
                                      # so its gradient reaches the fuse in one step. Our addition (the R2R
                                      # profile; docs/DECISIONS.md "Residual around BiLSTM_VA"); False = the paper
    decoder_objects: bool = True      # SAS only: the decoder also attends over the path's single objects (E_so
                                      # of every detection, with its view's angle and its step's h^va) beside
                                      # the steps; a learnt sentinel lets it look at none. Our addition (see
                                      # speaker.py); False = the paper's decoder (the paper profile)
    # --- regularisation ---
    dropout: float = 0.3              # embedding / hidden dropout
    feat_dropout: float = 0.3         # feature dropout on image features (EnvDrop-style)
    room_dropout: float = 0.0         # training: drop a whole item's room encoding with this probability, so
                                      # SAS also learns to speak without room labels (R2R: val_unseen has none)
    # --- special token ids (fixed by model.instruction_vocab) ---
    pad_id: int = 0
    unk_id: int = 1
    bos_id: int = 2
    eos_id: int = 3

    @property
    def special_ids(self) -> tuple[int, int, int, int]:
        """<PAD>, <UNK>, <BOS>, <EOS>: the ids that are not words."""
        return self.pad_id, self.unk_id, self.bos_id, self.eos_id

    def __post_init__(self):
        if self.arch not in ARCHS:
            raise ValueError(f"SpeakerConfig.arch: expected one of {ARCHS}, got {self.arch!r}")
        if self.affinity not in ("fixed", "learnt"):
            raise ValueError(f"SpeakerConfig.affinity: expected 'fixed' or 'learnt', got {self.affinity!r}")
        if self.pano_norm not in ("layer", "batch", "none"):
            raise ValueError(f"SpeakerConfig.pano_norm: expected 'layer', 'batch' or 'none', got {self.pano_norm!r}")
        if self.object_pool not in ("mean", "max"):
            raise ValueError(f"SpeakerConfig.object_pool: expected 'mean' or 'max', got {self.object_pool!r}")
        if not 0.0 <= self.room_dropout < 1.0:
            raise ValueError(f"SpeakerConfig.room_dropout: expected a probability in [0, 1), got {self.room_dropout}")
        if self.enc_hidden % 2:
            raise ValueError(f"SpeakerConfig.enc_hidden: expected an even size (two directions), got {self.enc_hidden}")
        if not 0 <= self.angle_dim <= self.view_dim or not 0 <= self.obj_geo_dim <= self.obj_dim:
            raise ValueError("SpeakerConfig: angle_dim/obj_geo_dim must not exceed view_dim/obj_dim")

    @classmethod
    def cpu(cls, arch: str = "sas", **overrides) -> "SpeakerConfig":
        """The ``cpu`` profile: hidden 128, one-layer BiLSTM_A, our additions on (``pano_norm``,
        ``tag_synthetic``, ``fuse_action``; ``decoder_objects``, which the ``sas`` variant turns off); feature
        dims from the provider (:meth:`with_dims`)."""
        kw = dict(arch=arch, word_emb=64, hidden=128, enc_hidden=128, qkv=128, action_emb=16, enc_layers=1)
        return cls(**{**kw, **overrides})

    @classmethod
    def paper(cls, arch: str = "sas", vocab_size: int = 992, **overrides) -> "SpeakerConfig":
        """The paper's model: its sizes (SAS: ~14.3M parameters with the R2R vocabulary, 992)
        and its formula as printed, so none of our additions: no LayerNorm before the gate
        g_t (``pano_norm``), no synthetic-data tag (``tag_synthetic``), the fuse without the
        step's own action (``fuse_action``), the decoder over the
        steps only (``decoder_objects``; True: 18.9M). Pass any of them to turn it on."""
        common = dict(arch=arch, vocab_size=vocab_size, n_views=36, view_dim=2176, angle_dim=128,
                      obj_dim=2048 + 4, obj_geo_dim=4, max_objects=6, sem_dim=3 * 300,
                      word_emb=300, hidden=512, dropout=0.5, feat_dropout=0.3,
                      pano_norm="none", tag_synthetic=False, decoder_objects=False, fuse_action=False)
        if arch == "sas":
            common.update(action_emb=64, enc_hidden=512, enc_layers=1, va_layers=1, qkv=768)
        else:  # Fried et al. 2018 / Tan et al. 2019 speakers: hidden 512 throughout
            common.update(action_emb=64, enc_hidden=512, enc_layers=1, va_layers=1, qkv=512)
        common.update(overrides)
        return cls(**common)

    def with_dims(self, dims: dict[str, int]) -> "SpeakerConfig":
        """Copy with the feature dims of a provider (``provider.dims``)."""
        kw = {"n_views": dims["n_views"], "view_dim": dims["view"], "obj_dim": dims["object"],
              "max_objects": dims["max_objects"], "sem_dim": dims["sem"]}
        for k in ("angle", "object_geo"):
            if k in dims:
                kw["angle_dim" if k == "angle" else "obj_geo_dim"] = dims[k]
        kw["angle_dim"] = min(kw.get("angle_dim", self.angle_dim), kw["view_dim"])
        kw["obj_geo_dim"] = min(kw.get("obj_geo_dim", self.obj_geo_dim), kw["obj_dim"])
        return dataclasses.replace(self, **kw)



# TrainConfig fields that may differ between a checkpoint and the run resuming it: they do
# not change what an iteration computes (only how long we run, how often we look).
RESUME_SAFE_FIELDS = frozenset({"iterations", "val_every", "ckpt_every", "log_every", "progress_bar",
                                "val_max_paths", "val_max_instructions"})


@dataclass(frozen=True)
class TrainConfig(Config):
    """Everything the training loop needs. Defaults: a small CPU run."""

    iterations: int = 2000
    batch_size: int = 16
    lr: float = 5e-4
    weight_decay: float = 0.01
    betas: tuple = (0.9, 0.999)
    schedule: str = "constant"        # "constant" | "linear" (decay to 0) | "cosine"
    warmup: int = 0                   # linear warm-up iterations
    grad_clip: float = 5.0            # max global grad norm; 0 disables
    seed: int = 0
    # --- objective: total = l_lm * L_LM + l_uls * L_ULS + l_tal * L_TAL ---
    lambda_lm: float = 2.0
    lambda_uls: float = 1.0
    lambda_tal: float = 1.0
    use_tal: bool = True
    use_uls: bool = True
    uls_ngram: int = 4                # n of the repeated n-grams that ULS penalises
    uls_len: int = 32                 # greedy continuation length
    uls_prefix_max: int = 40          # ground-truth prefix length ~ U[1, min(this, shortest instr)]
    uls_every: int = 1                # apply ULS every k-th iteration (2 ~ the reference code's rate 0.5)
    uls_start: int = 0                # first iteration with ULS: > 0 fine-tunes an LM-trained model with
                                      # it, as Welleck et al. 2020 apply sequence-level UL (see losses.py)
    word_dropout: float = 0.0         # share of the decoder's input words replaced by <UNK> (Bowman et al.
                                      # 2016): the language model alone cannot predict the next word, so the
                                      # speaker must read its path (docs/DECISIONS.md "Word dropout on R2R")
    # --- data mix ---
    pm_share: float = -1.0            # share of each batch drawn from the path-mixing items (split "pm");
                                      # < 0: PM items are part of one pool, sampled like the rest
    forcing: str = "teacher"          # "teacher" | "student"
    student_mode: str = "sample"      # student forcing: "sample" | "argmax" previous token
    student_share_max: float = 0.25   # student forcing: share of model tokens, ramped 0 -> this
    # --- validation / checkpoints / logs ---
    val_every: int = 500
    val_max_paths: int | None = None  # decode at most this many paths per val set (None: all)
    val_max_instructions: int | None = None  # val loss on at most this many instructions
    val_batch_size: int = 32
    decode_max_len: int = 80
    best_metric: str = "bleu4"        # "bleu4" | "cider" | "loss" (first val set) or "<name>_<metric>"
    ckpt_every: int = 500
    log_every: int = 10
    progress_bar: bool = True

    def __post_init__(self):
        if self.schedule not in ("constant", "linear", "cosine"):
            raise ValueError(f"TrainConfig.schedule: expected constant/linear/cosine, got {self.schedule!r}")
        if self.forcing not in ("teacher", "student"):
            raise ValueError(f"TrainConfig.forcing: expected 'teacher' or 'student', got {self.forcing!r}")
        if self.student_mode not in ("sample", "argmax"):
            raise ValueError(f"TrainConfig.student_mode: expected 'sample' or 'argmax', got {self.student_mode!r}")
        if self.pm_share > 1.0:
            raise ValueError(f"TrainConfig.pm_share: expected <= 1 (< 0 = one pool), got {self.pm_share}")
        if not 0.0 <= self.student_share_max <= 1.0:
            raise ValueError(f"TrainConfig.student_share_max: expected a share in [0, 1], got {self.student_share_max}")
        if not 0.0 <= self.word_dropout < 1.0:
            raise ValueError(f"TrainConfig.word_dropout: expected a share in [0, 1), got {self.word_dropout}")
        if self.uls_start < 0:
            raise ValueError(f"TrainConfig.uls_start: expected >= 0, got {self.uls_start}")
        if self.iterations < 0 or self.batch_size < 1:
            raise ValueError("TrainConfig: iterations must be >= 0 and batch_size >= 1")

    @classmethod
    def cpu(cls, **overrides) -> "TrainConfig":
        """The ``cpu`` profile: 1,200 iterations of batch 16 at lr 1e-3, the embedded DAG in
        ~11 min on 2 cores (docs/DECISIONS.md "CPU profile").

        lr 1e-3: both speakers still improve at 1,200 iterations with the paper's 5e-4; 2e-3
        with a cosine decay was worse for both. ``uls_every=2``: ULS on every other step, the
        published SAS code's rate of 0.5, which halves the cost of its greedy continuations.
        ``pm_share=0.15``: path-mixing items a fixed 15 % of each batch rather than 32 % of one
        pool (docs/DECISIONS.md "Share of path-mixing items"). ``best_metric="loss"`` (val_seen
        teacher-forced LM loss): on 60-80 validation paths the greedy BLEU-4 / CIDEr are noisy
        and reward generic text (the constant floor scores BLEU-4 30 on the embedded
        val_unseen); BLEU-4 selection picked SAS's iteration 400, whose panoramic branch was
        still dead (5 % unique instructions on val_unseen). SAS's panoramic branch comes alive
        after ~800-1,200 iterations (validation ``pano_g_std`` 0.004 at 400, 0.3-0.5 at 1,200)."""
        kw = dict(iterations=1200, batch_size=16, lr=1e-3, val_every=400, ckpt_every=200, log_every=20,
                  val_max_paths=120, val_max_instructions=240, uls_every=2, pm_share=0.15, best_metric="loss")
        return cls(**{**kw, **overrides})

    @classmethod
    def paper(cls, **overrides) -> "TrainConfig":
        """The paper's schedule: AdamW lr 5e-4, batch 8, 100k iterations, 2:1:1, TF + ULS + TAL."""
        kw = dict(iterations=100_000, batch_size=8, lr=5e-4, schedule="constant",
                  lambda_lm=2.0, lambda_uls=1.0, lambda_tal=1.0, use_tal=True, use_uls=True,
                  val_every=2000, ckpt_every=2000, log_every=50)
        kw.update(overrides)
        return cls(**kw)
