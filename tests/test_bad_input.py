"""Bad input as a table: every reader, one malformed input per row.

Each row writes one broken file (a valid tiny dataset, feature file, word-vector file,
knowledge file, checkpoint or configuration with one thing wrong), calls the reader the
stage calls, and checks the error names the file, the record and what was expected. A
representative subset (one per reader kind) then runs the real stage through ``luigi.build``
in a temporary artifact root: the build fails and no artifact of that stage is left.

docs/VALIDATION.md lists the same checks, one line each.
"""
from __future__ import annotations

import base64
import contextlib
import copy
import gzip
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import h5py
import numpy as np
import pytest
from pipeline_env import luigi_config

from pipeline.errors import InputError

SCAN = "scanA"
VPS = ["vp0", "vp1", "vp2", "vp3"]
N_VIEWS, DIM = 36, 2048


# ----------------------------------------------------------------------------- a tiny valid dataset
def _pose(x: float) -> list[float]:
    return [1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.5, 0.0, 0.0, 0.0, 1.0]


def conn_records() -> list[dict]:
    """Four viewpoints on a line 1 m apart, each joined to its neighbours."""
    adj = [[abs(i - j) == 1 for j in range(len(VPS))] for i in range(len(VPS))]
    return [{"image_id": v, "pose": _pose(float(i)), "included": True, "height": 1.5,
             "visible": list(adj[i]), "unobstructed": list(adj[i])} for i, v in enumerate(VPS)]


def r2r_records() -> list[dict]:
    return [{"distance": 2.0, "scan": SCAN, "path_id": 1, "path": ["vp0", "vp1", "vp2"], "heading": 0.0,
             "instructions": ["walk past the table and stop", "go straight to the door"]},
            {"distance": 1.0, "scan": SCAN, "path_id": 2, "path": ["vp3", "vp2"], "heading": 3.1,
             "instructions": ["turn around and stop"]}]


def fgr2r_records() -> list[dict]:
    recs = r2r_records()
    recs[0].update(new_instructions=repr([[["walk", "past", "the", "table"], ["and", "stop"]]]),
                   chunk_view=[[[1, 2], [2, 3]]])
    recs[1].update(new_instructions=repr([[["turn", "around", "and", "stop"]]]), chunk_view=[[[1, 2]]])
    return recs


def room_files() -> dict[str, str]:
    return {"train_room_pano_image.txt": "".join(f"./data/mp_sb/{SCAN}/{v}.jpg\n" for v in VPS),
            "train_room_pano_label.txt": "6\n6\n8\n12\n"}


def bbox_objects() -> dict:
    """REVERIE BBox content of viewpoint vp0: a bed seen in views 0 and 1, a lamp in view 12."""
    return {"vp0": {"5": {"name": "bed", "visible_pos": [0, 1], "bbox2d": [[100, 200, 120, 80], [0, 210, 60, 70]]},
                    "7": {"name": "table#lamp", "visible_pos": [12], "bbox2d": [[300, 100, 40, 60]]}}}


def objpos() -> dict:
    return {SCAN: {"5": [0.5, 1.2, 0.6], "7": [-0.4, 1.0, 1.1]}}


MAPPING_HEADER = "index\traw_category\tcategory\tcount\tmpcat40index\tmpcat40\n"
MAPPING_ROWS = ["1\tbed\tbed\t10\t11\tbed", "2\ttable lamp\tlamp\t4\t28\tlighting"]


def write_reverie(data: Path, bbox=None, pos=None, mapping=None) -> Path:
    """REVERIE's layout under a data directory (``REVERIE/BBox``, ``REVERIE/objpos.json``) and
    Matterport3D's ``matterport/category_mapping.tsv``; each argument mutates one file."""
    (data / "REVERIE" / "BBox").mkdir(parents=True, exist_ok=True)
    (data / "matterport").mkdir(exist_ok=True)
    objs = bbox_objects()
    text = bbox(objs) if bbox else None
    name = text[0] if isinstance(text, tuple) else f"{SCAN}_vp0.json"
    body = text[1] if isinstance(text, tuple) else text if isinstance(text, str) else json.dumps(objs)
    (data / "REVERIE" / "BBox" / name).write_text(body)
    obj = objpos()
    text = pos(obj) if pos else None
    (data / "REVERIE" / "objpos.json").write_text(text if isinstance(text, str) else json.dumps(obj))
    rows = list(MAPPING_ROWS)
    text = mapping(rows) if mapping else None
    (data / "matterport" / "category_mapping.tsv").write_text(
        text if isinstance(text, str) else MAPPING_HEADER + "\n".join(rows) + "\n")
    return data


def write_dataset(root: Path, r2r=None, fgr2r=None, conn=None, rooms=None, scans_txt: str | None = None,
                  reverie: dict | None = None) -> Path:
    """A data directory in the real R2R layout; each argument mutates one file's content
    (a function of the default records / lines) or, for fgr2r and rooms, adds that file."""
    data = root / "data"
    (data / "connectivity").mkdir(parents=True, exist_ok=True)
    (data / "R2R").mkdir(exist_ok=True)
    recs = conn_records()
    text = conn(recs) if conn else None
    (data / "connectivity" / f"{SCAN}_connectivity.json").write_text(text if isinstance(text, str) else json.dumps(recs))
    if scans_txt is not None:
        (data / "connectivity" / "scans.txt").write_text(scans_txt)
    recs = r2r_records()
    text = r2r(recs) if r2r else None
    (data / "R2R" / "R2R_train.json").write_text(text if isinstance(text, str) else json.dumps(recs))
    if fgr2r is not None:
        (data / "FGR2R").mkdir(exist_ok=True)
        recs = fgr2r_records()
        text = fgr2r(recs)
        (data / "FGR2R" / "FGR2R_train.json").write_text(text if isinstance(text, str) else json.dumps(recs))
    if rooms is not None:
        (data / "rooms").mkdir(exist_ok=True)
        files = room_files()
        rooms(files)
        for name, body in files.items():
            (data / "rooms" / name).write_text(body)
    if reverie is not None:
        write_reverie(data, **reverie)
    return data


def import_tiny(tmp: Path, **mutations):
    from pipeline.dataset.importer import import_dataset

    return import_dataset(write_dataset(tmp, **mutations), ["train"])


def _set(path: str, value):
    """Mutation: records[i][key] = value for a path 'i.key' (key may be nested 'i.key.j')."""
    def f(recs):
        *head, last = path.split(".")
        obj = recs
        for k in head:
            obj = obj[int(k)] if isinstance(obj, list) else obj[k]
        obj[int(last) if isinstance(obj, list) else last] = value
    return f


def _del(i: int, key: str):
    def f(recs):
        del recs[i][key]
    return f


def _scale_pose(i: int, factors: list[float]):
    def f(recs):
        p = recs[i]["pose"]
        for r in range(3):
            for c in range(3):
                p[4 * r + c] *= factors[r]
    return f


# ----------------------------------------------------------------------------- other readers' files
def _write(p: Path, text: str) -> Path:
    p.write_text(text)
    return p


def vocab_case(reader: str, text: str):
    def run(tmp: Path, ctx):
        from pipeline.language import referral
        from pipeline.perception.detection import classes

        path = _write(tmp / "objects_vocab.txt", text)
        (classes.load_vocab if reader == "detector" else referral.load_vocab)(path)
    return run


def glove_file(tmp: Path, lines: list[str]) -> Path:
    p = tmp / "glove.test.txt"
    p.write_text("\n".join(lines) + "\n")
    return p


GLOVE_OK = ["bed 0.1 0.2 0.3", "kitchen 0.4 0.5 0.6", "table 0.7 0.8 0.9"]


def read_glove(tmp: Path, lines: list[str]):
    from pipeline.knowledge.glove import load_glove

    return load_glove(str(glove_file(tmp, lines)))


def _edge(start="/c/en/bed", end="/c/en/bedroom", weight=1.0):
    return {"start": {"@id": start}, "end": {"@id": end}, "rel": {"@id": "/r/AtLocation"}, "weight": weight}


def read_conceptnet_json(tmp: Path, obj: Any, raw: str | None = None):
    from pipeline.knowledge.conceptnet import load_knowledge

    p = tmp / "edges.json"
    p.write_text(raw if raw is not None else json.dumps(obj))
    return load_knowledge([str(p)])


def read_conceptnet_csv(tmp: Path, lines: list[str]):
    from pipeline.knowledge.conceptnet import load_knowledge

    p = tmp / "assertions.csv.gz"
    with gzip.open(p, "wt") as h:
        h.write("\n".join(lines) + "\n")
    return load_knowledge([str(p)])


def _tsv_line(scan: str, vp: str, arr: np.ndarray | None = None, raw: str | None = None) -> str:
    feats = raw if raw is not None else base64.b64encode(np.ascontiguousarray(arr, np.float32).tobytes()).decode()
    return "\t".join([scan, vp, "640", "480", "60", feats])


def read_tsv_rows(tmp: Path, lines: list[str]):
    from pipeline.perception.features import read_tsv

    p = tmp / "ResNet-152-imagenet.tsv"
    p.write_text("\n".join(lines) + "\n")
    return list(read_tsv(p))


def read_h5_rows(tmp: Path, arrays: dict[str, np.ndarray] | None = None, raw: bytes | None = None):
    from pipeline.perception.features import read_h5

    p = tmp / "features.h5"
    if raw is not None:
        p.write_bytes(raw)
    else:
        with h5py.File(p, "w") as f:
            for k, a in arrays.items():
                f.create_dataset(k, data=a)
    return list(read_h5(p))


def _feats(n=N_VIEWS, d=DIM, nan=False):
    a = np.random.default_rng(0).random((n, d), dtype=np.float32)
    if nan:
        a[3, 7] = np.nan
    return a


def reverie_case(part: str, **mut):
    """Read one scan's REVERIE files the way the reverie backend does."""
    def run(tmp: Path, ctx):
        from pipeline.perception import reverie

        data = write_dataset(tmp, reverie=mut)
        vps = import_tiny(tmp)["viewpoints"]
        if part == "bbox":
            reverie.read_scan_boxes(data / "REVERIE" / "BBox", SCAN, vps)
        elif part == "objpos":
            reverie.read_objpos(data / "REVERIE" / "objpos.json", [SCAN])
        else:
            reverie.read_category_mapping(data / "matterport" / "category_mapping.tsv")
    return run


SKY_FACE = 8


def write_skyboxes(sky: Path, faces=6, face_size=None, face_mode="RGB", depth_mode="I;16", depth_width=None,
                   small_only=False, small_width=None, broken_face: int | None = None) -> Path:
    """Matterport3D skybox files of every tiny-dataset viewpoint under ``sky/<scan>/...``,
    with one property changed for vp0."""
    from PIL import Image

    from pipeline.perception import skybox as sb

    for vp in VPS:
        first = vp == "vp0"
        p = sb.skybox_paths(sky, SCAN, vp)
        p["depth"].parent.mkdir(parents=True, exist_ok=True)
        if small_only:
            w = small_width if (first and small_width) else 6 * SKY_FACE
            Image.new("RGB", (w, SKY_FACE), (90, 120, 150)).save(p["small"])
        else:
            for k, f in enumerate(p["faces"][: faces if first else 6]):
                n = face_size if (first and face_size and k == 3) else SKY_FACE
                Image.new(face_mode if first and k == 3 else "RGB", (n, n), 128).save(f, "JPEG")
                if first and broken_face == k:
                    f.write_bytes(f.read_bytes()[:40])
        depth = np.full((SKY_FACE, (depth_width if first and depth_width else 6 * SKY_FACE)), 8000, np.uint16)
        im = Image.fromarray(depth) if not (first and depth_mode == "L") else Image.fromarray((depth // 64).astype(np.uint8))
        im.save(p["depth"])
    return sky


def skybox_case(**kw):
    def run(tmp: Path, ctx):
        from pipeline.perception import skybox as sb

        sky = write_skyboxes(tmp / "scans", **kw)
        sb.read_skybox(sky, SCAN, "vp0", rgb="small" if kw.get("small_only") else "auto")
    return run


def skybox_poses_case(tmp: Path, ctx):
    from pipeline.perception import skybox as sb

    data = write_dataset(tmp, conn=_scale_pose(2, [1.0, 1.0, -1.0]))
    sb.load_poses(data / "connectivity" / f"{SCAN}_connectivity.json")


# ----------------------------------------------------------------------------- checkpoints
@pytest.fixture(scope="module")
def speaker_ckpt(tmp_path_factory):
    """A real speaker checkpoint (0 iterations) on the tiny dataset, with its vocabulary and configs."""
    import torch

    from model.config import SpeakerConfig, TrainConfig
    from model.data import ArrayFeatureProvider, SpeakerDataset
    from model.instruction_vocab import Vocab
    from model.train import train_speaker

    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("speaker")
    t = import_tiny(tmp)
    keys = sorted({(s, v) for s, p in zip(t["paths"].scan, t["paths"].path) for v in p})
    provider = ArrayFeatureProvider.random(keys, {"n_views": 36, "view": 12, "max_objects": 2, "object": 6,
                                                  "sem": 6}, seed=0)
    vocab = Vocab.build(t["instructions"]["text"], min_count=1)
    ds = SpeakerDataset(t["paths"], t["instructions"], t["edges"], t["viewpoints"], provider, vocab, max_len=20)
    model = SpeakerConfig(hidden=8, enc_hidden=8, qkv=8, word_emb=8, action_emb=4, enc_layers=1)
    train = TrainConfig(iterations=0, batch_size=2, progress_bar=False)
    res = train_speaker(train, model, ds, None, tmp / "run")
    return {"path": res.last_checkpoint, "vocab": vocab, "model_cfg": res.model_cfg, "train_cfg": train,
            "n_train": len(ds)}


@pytest.fixture(scope="module")
def detector_ckpt(tmp_path_factory):
    import torch

    from pipeline.perception.detection import model as det

    torch.set_num_threads(1)
    build = det.build_kwargs(3)
    path = tmp_path_factory.mktemp("detector") / "detector.pt"
    det.save_detector(det.build_detector(**build), path, ["__background__", "bed", "chair"], build)
    return {"path": path, "vocab": ["__background__", "bed", "chair"], "build": build}


def _truncated(src: Path, dst: Path) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[: len(data) // 2])
    return dst


def speaker_case(kind: str):
    def run(tmp: Path, ctx):
        import torch

        from model.train import check_checkpoint, load_checkpoint, load_speaker

        s = ctx.fixture("speaker_ckpt")
        if kind == "truncated":
            load_checkpoint(_truncated(s["path"], tmp / "last.pt"))
        elif kind == "foreign":
            torch.save({"weights": torch.zeros(3)}, tmp / "last.pt")
            load_checkpoint(tmp / "last.pt")
        elif kind == "vocab":
            from model.instruction_vocab import Vocab

            load_speaker(s["path"], vocab=Vocab(s["vocab"].words[::-1]))
        elif kind == "model_config":
            load_speaker(s["path"], model_cfg=s["model_cfg"].replace(hidden=16))
        elif kind == "train_config":
            ckpt = load_checkpoint(s["path"])
            check_checkpoint(ckpt, s["path"], train_cfg=s["train_cfg"].__class__(
                **{**s["train_cfg"].to_dict(), "lr": 1.0, "betas": tuple(s["train_cfg"].betas)}))
        elif kind == "n_train":
            ckpt = load_checkpoint(s["path"])
            check_checkpoint(ckpt, s["path"], n_train=s["n_train"] + 1)
    return run


def detector_case(kind: str):
    def run(tmp: Path, ctx):
        import torch

        from pipeline.perception.detection import model as det

        d = ctx.fixture("detector_ckpt")
        if kind == "truncated":
            det.load_detector(_truncated(d["path"], tmp / "detector.pt"))
            return
        ckpt = torch.load(d["path"], weights_only=True)
        if kind == "missing_key":
            del ckpt["build"]
        elif kind == "format":
            ckpt["format"] = "some-other-detector/1"
        elif kind == "num_classes":
            ckpt["build"] = {**ckpt["build"], "num_classes": 5}
        elif kind == "state":
            ckpt["model_state"] = {k: v for k, v in ckpt["model_state"].items() if "box_predictor" not in k}
        torch.save(ckpt, tmp / "detector.pt")
        vocab = {"vocab_count": d["vocab"][:2], "vocab_name": ["__background__", "bed", "sofa"]}.get(kind)
        det.load_detector(tmp / "detector.pt", vocab=vocab)
    return run


# ----------------------------------------------------------------------------- configuration
def config_case(section: str, body: str):
    def run(tmp: Path, ctx):
        import tasks  # noqa: F401  (registers the stages whose parameters are checked)
        from dag.config_check import check_config

        p = tmp / "bad.cfg"
        p.write_text(f"[{section}]\n{body}\n")
        with luigi_config(p):
            check_config()
    return run


def task_config_case(factory: Callable[[], Any]):
    """A value given to the task itself (``--Section-option`` on the command line)."""
    def run(tmp: Path, ctx):
        import tasks  # noqa: F401
        from dag.config_check import check_task

        check_task(factory())
    return run


# ----------------------------------------------------------------------------- the table
@dataclass
class Case:
    id: str
    run: Callable[[Path, Any], Any]
    file: str                  # the error's file ends with this
    record: Any                # the error's record (str-compared); None = the file as a whole
    field: str | None          # the error's field
    expected: str              # a part of the error's ``expected``
    error: type = InputError


def R(mut, **kw):
    return lambda tmp, ctx: import_tiny(tmp, r2r=mut, **kw)


def F(mut):
    return lambda tmp, ctx: import_tiny(tmp, fgr2r=mut)


def C(mut, **kw):
    return lambda tmp, ctx: import_tiny(tmp, conn=mut, **kw)


def ROOMS(mut):
    return lambda tmp, ctx: import_tiny(tmp, rooms=mut)


R2R_FILE, FG_FILE = "R2R/R2R_train.json", "FGR2R/FGR2R_train.json"
CONN_FILE = f"connectivity/{SCAN}_connectivity.json"
nan = float("nan")

CASES = [
    # --- R2R JSON
    Case("r2r-missing-key", R(_del(0, "instructions")), R2R_FILE, 1, "instructions", "a required field"),
    Case("r2r-path-id-word", R(_set("0.path_id", "first")), R2R_FILE, "#0", "path_id", "an integer path id"),
    Case("r2r-path-not-list", R(_set("0.path", "vp0")), R2R_FILE, 1, "path", "a non-empty list of viewpoint ids"),
    Case("r2r-empty-path", R(_set("1.path", [])), R2R_FILE, 2, "path", "a non-empty list of viewpoint ids"),
    Case("r2r-heading-text", R(_set("0.heading", "north")), R2R_FILE, 1, "heading", "a finite number"),
    Case("r2r-distance-nan", R(_set("0.distance", nan)), R2R_FILE, 1, "distance", "a finite number"),
    Case("r2r-distance-negative", R(_set("0.distance", -2.0)), R2R_FILE, 1, "distance", "a distance >= 0"),
    Case("r2r-no-instructions", R(_set("1.instructions", [])), R2R_FILE, 2, "instructions", "a non-empty list"),
    Case("r2r-blank-instruction", R(_set("0.instructions.1", "  ")), R2R_FILE, "1_1", "instructions[1]",
         "a non-empty instruction"),
    Case("r2r-unknown-viewpoint", R(_set("0.path.2", "vpX")), R2R_FILE, 1, "path[2]",
         f"a viewpoint of scan {SCAN}'s connectivity graph"),
    Case("r2r-unknown-scan", R(_set("1.scan", "scanB")), R2R_FILE, 2, "scan", "a scan with a connectivity graph"),
    Case("r2r-hop-without-edge", R(_set("0.path", ["vp0", "vp2"])), R2R_FILE, 1, "path[1]",
         "reachable by an unobstructed edge"),
    Case("r2r-duplicate-path-id", R(_set("1.path_id", 1)), R2R_FILE, 1, "path_id", "path ids unique"),
    Case("r2r-scan-id-escapes", R(_set("0.scan", "../x")), R2R_FILE, 1, "scan", "a plain scan id"),
    Case("r2r-top-level-object", R(lambda recs: json.dumps({"paths": recs})), R2R_FILE, None, None,
         "a JSON list of path records"),
    Case("r2r-record-not-object", R(lambda recs: json.dumps([recs[0], 7])), R2R_FILE, "#1", None, "a JSON object"),
    Case("r2r-malformed-json", R(lambda recs: '[\n  {"path_id": 1,,}\n]'), R2R_FILE, "line 2 column 17", None,
         "valid JSON"),
    # --- FGR2R JSON
    Case("fgr2r-missing-chunk-view", F(_del(0, "chunk_view")), FG_FILE, 1, "chunk_view", "a required field"),
    Case("fgr2r-new-instructions-unparsable", F(_set("0.new_instructions", "[[['walk'")), FG_FILE, 1,
         "new_instructions", "a Python literal list"),
    Case("fgr2r-new-instructions-wrong-type", F(_set("0.new_instructions", "[1, 2]")), FG_FILE, 1,
         "new_instructions", "per instruction a list of sub-instructions"),
    Case("fgr2r-chunk-view-count", F(_set("0.chunk_view", [])), FG_FILE, 1, "chunk_view",
         "one span list per annotated instruction (1)"),
    Case("fgr2r-chunk-view-past-end", F(_set("0.chunk_view.0.1", [2, 9])), FG_FILE, "1_0", "chunk_view[0]",
         "1 <= start <= end <= 3"),
    Case("fgr2r-chunk-view-gap", F(_set("0.chunk_view.0", [[1, 1], [3, 3]])), FG_FILE, "1_0", "chunk_view[0]",
         "spans without gaps"),
    # --- connectivity
    Case("conn-ragged-visible", C(_set("2.visible", [True, False])), CONN_FILE, "vp2", "visible",
         "a list of 4 booleans"),
    Case("conn-ragged-unobstructed", C(_set("1.unobstructed", [True] * 5)), CONN_FILE, "vp1", "unobstructed",
         "a list of 4 booleans"),
    Case("conn-unobstructed-not-bool", C(_set("1.unobstructed", [1, 0, 1, 0])), CONN_FILE, "vp1", "unobstructed",
         "booleans"),
    Case("conn-pose-scaled", C(_scale_pose(1, [2.0, 2.0, 2.0])), CONN_FILE, "vp1", "pose",
         "a rigid 4x4 transform"),
    Case("conn-pose-sheared", C(_set("3.pose.1", 0.3)), CONN_FILE, "vp3", "pose", "orthonormal rotation"),
    Case("conn-pose-reflection", C(_scale_pose(0, [1.0, 1.0, -1.0])), CONN_FILE, "vp0", "pose", "det +1"),
    Case("conn-pose-last-row", C(_set("2.pose.14", 1.0)), CONN_FILE, "vp2", "pose", "last row 0 0 0 1"),
    Case("conn-pose-15-numbers", C(lambda r: r[1]["pose"].pop()), CONN_FILE, "vp1", "pose", "a list of 16 numbers"),
    Case("conn-pose-nan", C(_set("2.pose.3", nan)), CONN_FILE, "vp2", "pose/height", "finite numbers"),
    Case("conn-pose-text", C(_set("0.pose.5", "one")), CONN_FILE, "vp0", "pose", "numbers"),
    Case("conn-included-not-bool", C(_set("1.included", 1)), CONN_FILE, "vp1", "included", "true or false"),
    Case("conn-duplicate-viewpoint", C(_set("3.image_id", "vp0")), CONN_FILE, "vp0", "image_id",
         "viewpoint ids unique"),
    Case("conn-missing-height", C(_del(2, "height")), CONN_FILE, "vp2", "height", "a required field"),
    Case("conn-empty", C(lambda r: "[]"), CONN_FILE, None, None, "a non-empty JSON list"),
    Case("conn-listed-scan-missing", C(None, scans_txt=f"{SCAN}\nscanZ\n"), "connectivity/scanZ_connectivity.json",
         None, None, "the connectivity graph of scan scanZ"),
    Case("conn-listed-scan-id-bad", C(None, scans_txt=f"{SCAN}\nscan Z\n"), "connectivity/scans.txt", "line 2",
         "scan", "a plain scan id"),
    # --- room labels
    Case("rooms-label-out-of-range", ROOMS(lambda f: f.update({"train_room_pano_label.txt": "6\n6\n13\n12\n"})),
         "rooms/train_room_pano_label.txt", "line 3", "label", "an integer 1..12"),
    Case("rooms-label-not-number", ROOMS(lambda f: f.update({"train_room_pano_label.txt": "6\nkitchen\n8\n12\n"})),
         "rooms/train_room_pano_label.txt", "line 2", "label", "an integer 1..12"),
    Case("rooms-line-count", ROOMS(lambda f: f.update({"train_room_pano_label.txt": "6\n6\n8\n"})),
         "rooms/train_room_pano_label.txt", "line 4", None, "4 lines, one per line of train_room_pano_image.txt"),
    Case("rooms-image-lines-short", ROOMS(lambda f: f.update({"train_room_pano_image.txt": f"{SCAN}/vp0.jpg\n"})),
         "rooms/train_room_pano_image.txt", "line 2", None, "4 lines, one per line of train_room_pano_label.txt"),
    Case("rooms-image-path", ROOMS(lambda f: f.update({"train_room_pano_image.txt":
                                                      f"{SCAN}/vp0.jpg\n{SCAN}/vp1.png\n{SCAN}/vp2.jpg\n{SCAN}/vp3.jpg\n"})),
         "rooms/train_room_pano_image.txt", "line 2", "image path", "'<scan>/<pano_id>.jpg'"),
    Case("rooms-conflicting-labels", ROOMS(lambda f: f.update({
        "test_room_pano_image.txt": f"{SCAN}/vp1.jpg\n", "test_room_pano_label.txt": "10\n"})),
         "rooms", f"{SCAN}/vp1", "room", "one room label per viewpoint"),
    Case("rooms-pair-missing", ROOMS(lambda f: f.update({"test_room_pano_image.txt": f"{SCAN}/vp1.jpg\n"})),
         "rooms/test_room_pano_label.txt", None, None, "an image/label file pair"),
    # --- GloVe text vectors
    Case("glove-short-row", lambda tmp, ctx: read_glove(tmp, GLOVE_OK[:1] + ["kitchen 0.4 0.5"] + GLOVE_OK[2:]),
         "glove.test.txt", "line 2", "vector", "3 values (as on line 1)"),
    Case("glove-long-row", lambda tmp, ctx: read_glove(tmp, GLOVE_OK + ["chair 0.1 0.2 0.3 0.4"]),
         "glove.test.txt", "line 4", "vector", "3 values (as on line 1)"),
    Case("glove-nan", lambda tmp, ctx: read_glove(tmp, GLOVE_OK + ["chair 0.1 nan 0.3"]),
         "glove.test.txt", "line 4 ('chair')", "vector", "finite numbers"),
    Case("glove-inf", lambda tmp, ctx: read_glove(tmp, ["sofa inf 0 0"] + GLOVE_OK),
         "glove.test.txt", "line 1 ('sofa')", "vector", "finite numbers"),
    Case("glove-not-a-number", lambda tmp, ctx: read_glove(tmp, GLOVE_OK + ["chair 0.1 0,2 0.3"]),
         "glove.test.txt", "line 4", "vector", "numbers"),
    Case("glove-empty", lambda tmp, ctx: read_glove(tmp, []), "glove.test.txt", "line 1", "vector",
         "'word v1 ... vD'"),
    # --- ConceptNet
    Case("conceptnet-top-level-list", lambda tmp, ctx: read_conceptnet_json(tmp, [_edge()]), "edges.json",
         "top level", "json", "an object {head: [edges]}"),
    Case("conceptnet-edges-not-list", lambda tmp, ctx: read_conceptnet_json(tmp, {"bed": _edge()}), "edges.json",
         "bed", None, "a list of ConceptNet edge objects"),
    Case("conceptnet-edge-without-end", lambda tmp, ctx: read_conceptnet_json(
        tmp, {"bed": [_edge(), {"start": {"@id": "/c/en/bed"}, "weight": 1.0}]}), "edges.json", "bed[1]",
         "start/end/@id", "ConceptNet edge objects"),
    Case("conceptnet-id-not-text", lambda tmp, ctx: read_conceptnet_json(tmp, {"bed": [_edge(end=7)]}),
         "edges.json", "bed[0]", "start/end/@id", "ConceptNet edge objects"),
    Case("conceptnet-weight-nan", lambda tmp, ctx: read_conceptnet_json(tmp, {"bed": [_edge(), _edge(weight=nan)]}),
         "edges.json", "bed[1]", "weight", "a finite number"),
    Case("conceptnet-weight-text", lambda tmp, ctx: read_conceptnet_json(tmp, {"bed": [_edge(weight="heavy")]}),
         "edges.json", "bed[0]", "weight", "a finite number"),
    Case("conceptnet-malformed-json", lambda tmp, ctx: read_conceptnet_json(tmp, None, raw='{"bed": [}'),
         "edges.json", "line 1", "json", "valid JSON"),
    Case("conceptnet-csv-no-parsable-line", lambda tmp, ctx: read_conceptnet_csv(
        tmp, ["/a/x\t/r/AtLocation\t/c/en/bed", "/a/y\t/r/AtLocation\t/c/en/pillow\t/c/en/bed\tnot json"]),
         "assertions.csv.gz", "line 1", "columns", "5 tab-separated columns"),
    Case("conceptnet-csv-weight-nan", lambda tmp, ctx: read_conceptnet_csv(
        tmp, ["/a/x\t/r/AtLocation\t/c/en/bed\t/c/en/bedroom\t" + json.dumps({"weight": 2.0}),
              "/a/y\t/r/AtLocation\t/c/en/pillow\t/c/en/bed\t" + json.dumps({"weight": nan})]),
         "assertions.csv.gz", "line 2", "weight", "a finite number"),
    # --- R2R features TSV
    Case("tsv-missing-column", lambda tmp, ctx: read_tsv_rows(tmp, ["\t".join([SCAN, "vp0", "640", "480", "60"])]),
         "ResNet-152-imagenet.tsv", "line 1", "columns", "6 tab-separated fields"),
    Case("tsv-wrong-shape", lambda tmp, ctx: read_tsv_rows(tmp, [_tsv_line(SCAN, "vp0", _feats()),
                                                                 _tsv_line(SCAN, "vp1", _feats(n=35))]),
         "ResNet-152-imagenet.tsv", f"line 2 ({SCAN}_vp1)", "features", "36x2048 float32"),
    Case("tsv-nan", lambda tmp, ctx: read_tsv_rows(tmp, [_tsv_line(SCAN, "vp0", _feats(nan=True))]),
         "ResNet-152-imagenet.tsv", f"line 1 ({SCAN}_vp0)", "features", "finite float32 values"),
    Case("tsv-not-base64", lambda tmp, ctx: read_tsv_rows(tmp, [_tsv_line(SCAN, "vp0", raw="@@not base64@@")]),
         "ResNet-152-imagenet.tsv", f"line 1 ({SCAN}_vp0)", "features", "base64 float32 data"),
    # --- HDF5 features
    Case("h5-wrong-views", lambda tmp, ctx: read_h5_rows(tmp, {f"{SCAN}_vp0": _feats(n=35, d=8)}), "features.h5",
         f"{SCAN}_vp0", "shape", "(36, D)"),
    Case("h5-one-dimensional", lambda tmp, ctx: read_h5_rows(tmp, {f"{SCAN}_vp0": np.zeros(36, np.float32)}),
         "features.h5", f"{SCAN}_vp0", "shape", "(36, D)"),
    Case("h5-nan", lambda tmp, ctx: read_h5_rows(tmp, {f"{SCAN}_vp0": _feats(d=8),
                                                       f"{SCAN}_vp1": _feats(d=8, nan=True)}),
         "features.h5", f"{SCAN}_vp1", "features", "finite values"),
    Case("h5-ragged-dim", lambda tmp, ctx: read_h5_rows(tmp, {f"{SCAN}_vp0": _feats(d=8), f"{SCAN}_vp1": _feats(d=9)}),
         "features.h5", f"{SCAN}_vp1", "shape", "(36, 8) like the first dataset"),
    Case("h5-not-hdf5", lambda tmp, ctx: read_h5_rows(tmp, raw=b"\x89HDF\r\n\x1a\n" + b"\0" * 40), "features.h5",
         None, None, "an HDF5 file"),
    # --- REVERIE boxes and centres, Matterport3D category mapping
    Case("reverie-file-of-unknown-viewpoint", reverie_case("bbox", bbox=lambda o: (f"{SCAN}_vpX.json", json.dumps(
        {"vpX": o["vp0"]}))), f"REVERIE/BBox/{SCAN}_vpX.json", "vpX", "file name", "<viewpoint of the scanA"),
    Case("reverie-top-level-key", reverie_case("bbox", bbox=lambda o: json.dumps({"vp1": o["vp0"]})),
         f"REVERIE/BBox/{SCAN}_vp0.json", "top level", None, "one key, the file's viewpoint vp0"),
    Case("reverie-boxes-per-view", reverie_case("bbox", bbox=_set("vp0.5.bbox2d", [[100, 200, 120, 80]])),
         f"REVERIE/BBox/{SCAN}_vp0.json", "vp0/5", "bbox2d", "2 boxes, one per visible_pos entry"),
    Case("reverie-view-out-of-range", reverie_case("bbox", bbox=_set("vp0.7.visible_pos", [36])),
         f"REVERIE/BBox/{SCAN}_vp0.json", "vp0/7", "visible_pos", "view indices 0..35"),
    Case("reverie-view-repeated", reverie_case("bbox", bbox=_set("vp0.5.visible_pos", [1, 1])),
         f"REVERIE/BBox/{SCAN}_vp0.json", "vp0/5", "visible_pos", "each view once per object"),
    Case("reverie-box-three-numbers", reverie_case("bbox", bbox=_set("vp0.7.bbox2d", [[300, 100, 40]])),
         f"REVERIE/BBox/{SCAN}_vp0.json", "vp0/7", "bbox2d", "[x, y, w, h]: four numbers"),
    Case("reverie-box-nan", reverie_case("bbox", bbox=_set("vp0.5.bbox2d.1.2", nan)),
         f"REVERIE/BBox/{SCAN}_vp0.json", "vp0/5", "bbox2d", "finite numbers"),
    Case("reverie-object-id-word", reverie_case("bbox", bbox=lambda o: o["vp0"].update({"lamp": o["vp0"].pop("7")})),
         f"REVERIE/BBox/{SCAN}_vp0.json", "vp0/lamp", "object id", "a non-negative integer id"),
    Case("reverie-centre-two-numbers", reverie_case("objpos", pos=_set(f"{SCAN}.7", [0.1, 0.2])),
         "REVERIE/objpos.json", f"{SCAN}/7", None, "[x, y, z]: three numbers"),
    Case("reverie-centre-nan", reverie_case("objpos", pos=_set(f"{SCAN}.5.2", nan)), "REVERIE/objpos.json",
         f"{SCAN}/5", None, "finite coordinates"),
    Case("mapping-missing-column", reverie_case("mapping", mapping=lambda rows: "index\traw_category\tcategory\n"),
         "matterport/category_mapping.tsv", "header", "mpcat40index", "tab-separated columns including"),
    Case("mapping-duplicate-label", reverie_case("mapping", mapping=lambda rows: rows.append(
        "3\tbed\tbed\t2\t11\tbed")), "matterport/category_mapping.tsv", "line 4", "raw_category", "each raw label once"),
    Case("mapping-mpcat40-out-of-range", reverie_case("mapping", mapping=_set("1", "2\ttable lamp\tlamp\t4\t42\tx")),
         "matterport/category_mapping.tsv", "line 3 (table lamp)", "mpcat40index", "an integer 0..41"),
    # --- Matterport3D skyboxes
    Case("skybox-face-missing", skybox_case(faces=5), f"{SCAN}/matterport_skybox_images/vp0_skybox5_sami.jpg",
         f"{SCAN}/vp0", None, "skybox face 5 of 6"),
    Case("skybox-face-size", skybox_case(face_size=6), f"{SCAN}/matterport_skybox_images/vp0_skybox3_sami.jpg",
         f"{SCAN}/vp0", "size", "a square face of 8 x 8"),
    Case("skybox-face-grey", skybox_case(face_mode="L"), f"{SCAN}/matterport_skybox_images/vp0_skybox3_sami.jpg",
         f"{SCAN}/vp0", "mode", "a 3-channel RGB JPEG"),
    Case("skybox-face-truncated", skybox_case(broken_face=2),
         f"{SCAN}/matterport_skybox_images/vp0_skybox2_sami.jpg", f"{SCAN}/vp0", None, "a readable image"),
    Case("skybox-strip-width", skybox_case(small_only=True, small_width=5 * SKY_FACE),
         f"{SCAN}/matterport_skybox_images/vp0_skybox_small.jpg", f"{SCAN}/vp0", "size",
         "six square faces side by side"),
    Case("skybox-depth-8-bit", skybox_case(depth_mode="L"),
         f"{SCAN}/matterport_skybox_images/vp0_skybox_depth_small.png", f"{SCAN}/vp0", "mode",
         "a single-channel 16-bit PNG"),
    Case("skybox-depth-width", skybox_case(depth_width=5 * SKY_FACE),
         f"{SCAN}/matterport_skybox_images/vp0_skybox_depth_small.png", f"{SCAN}/vp0", "size",
         "six square faces side by side"),
    Case("skybox-pose-reflection", skybox_poses_case, CONN_FILE, "vp2", "pose", "a rigid transform"),
    # --- class vocabularies (Visual Genome objects_vocab.txt: detector classes, landmark names)
    Case("detector-vocab-blank-line", vocab_case("detector", "bed,beds\n , \nchair\n"), "objects_vocab.txt",
         "line 2", None, "at least one class name"),
    Case("detector-vocab-empty", vocab_case("detector", ""), "objects_vocab.txt", None, None,
         "at least one class line"),
    Case("landmark-vocab-only-commas", vocab_case("landmarks", "bed\n,,\n"), "objects_vocab.txt", "line 2", None,
         "comma-separated names"),
    # --- speaker checkpoints
    Case("speaker-truncated", speaker_case("truncated"), "last.pt", None, None, "a speaker checkpoint"),
    Case("speaker-foreign-file", speaker_case("foreign"), "last.pt", None, "format", "sas-speaker-checkpoint/1"),
    Case("speaker-other-vocabulary", speaker_case("vocab"), "last.pt", None, "vocab", "the vocabulary of this run"),
    Case("speaker-other-model-config", speaker_case("model_config"), "last.pt", None, "model_config.hidden", "16"),
    Case("speaker-other-train-config", speaker_case("train_config"), "last.pt", None, "train_config.lr", "1.0"),
    Case("speaker-other-training-set", speaker_case("n_train"), "last.pt", None, "data_order.n",
         "a training set of"),
    # --- detector checkpoints
    Case("detector-truncated", detector_case("truncated"), "detector.pt", None, None,
         "a torch.save'd detector checkpoint"),
    Case("detector-missing-key", detector_case("missing_key"), "detector.pt", None, "build",
         "a key of the detector checkpoint format"),
    Case("detector-other-format", detector_case("format"), "detector.pt", None, "format", "checkpoint format"),
    Case("detector-other-vocabulary-size", detector_case("vocab_count"), "detector.pt", None, "class_names",
         "2 classes"),
    Case("detector-other-vocabulary-name", detector_case("vocab_name"), "detector.pt", "class id 2", "class_names",
         "'sofa'"),
    Case("detector-other-config", detector_case("num_classes"), "detector.pt", None, "build.num_classes",
         "3 (len(class_names))"),
    Case("detector-weights-of-another-model", detector_case("state"), "detector.pt", None, "model_state",
         "weights of a fasterrcnn_tiny"),
    # --- luigi.cfg values
    Case("cfg-speaker-lr-negative", config_case("TrainSpeaker", "lr = -0.001"), "bad.cfg", "[TrainSpeaker]", "lr",
         "a number > 0"),
    Case("cfg-speaker-dropout-one", config_case("TrainSpeaker", "dropout = 1.0"), "bad.cfg", "[TrainSpeaker]",
         "dropout", "a number in [0, 1)"),
    Case("cfg-world-rooms-reversed", config_case("BuildWorld", "rooms_per_house = [8, 5]"), "bad.cfg",
         "[BuildWorld]", "rooms_per_house", "[low, high] with low <= high"),
    Case("cfg-world-no-train-house", config_case("BuildWorld", "n_train_houses = 0"), "bad.cfg", "[BuildWorld]",
         "n_train_houses", "a number >= 1"),
    Case("cfg-boxes-threshold", config_case("PrecomputeBoxes", "score_threshold = 1.5"), "bad.cfg",
         "[PrecomputeBoxes]", "score_threshold", "a number in [0, 1)"),
    Case("cfg-r4r-threshold", config_case("DeriveR4R", "distance_threshold = -3"), "bad.cfg", "[DeriveR4R]",
         "distance_threshold", "a number >= 0"),
    Case("cfg-mix-lengths-crossed", config_case("MixPaths", "min_length = 12.0\nmax_length = 6.0"), "bad.cfg",
         "[MixPaths]", "max_length", "a value >= min_length (12.0)"),
    Case("cfg-generate-beam-zero", config_case("Generate", "beam_width = 0"), "bad.cfg", "[Generate]",
         "beam_width", "a number >= 1"),
    Case("cfg-not-a-number", config_case("TrainARL", "policy_lr = fast"), "bad.cfg", "[TrainARL]", "policy_lr",
         "a number > 0"),
    Case("cfg-command-line-value", task_config_case(lambda: __import__("tasks").DeriveR4R(max_paths=-1)),
         "command line", "[DeriveR4R]", "max_paths", "a number >= 0"),
]


class Ctx:
    def __init__(self, request):
        self.request = request

    def fixture(self, name):
        return self.request.getfixturevalue(name)


def test_the_table_is_large_and_ids_are_unique():
    assert len(CASES) >= 40
    assert len({c.id for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_names_file_record_and_expectation(case, tmp_path, request):
    with pytest.raises(case.error) as info:
        case.run(tmp_path, Ctx(request))
    e = info.value
    assert isinstance(e, InputError)
    assert Path(e.file).as_posix().endswith(case.file), (e.file, str(e))
    assert (e.record is None) if case.record is None else (str(e.record) == str(case.record)), (e.record, str(e))
    assert e.field == case.field, (e.field, str(e))
    assert case.expected in str(e.expected), (e.expected, str(e))
    # the message a user reads holds all three
    msg = str(e)
    assert msg.startswith(e.file) and f"expected {e.expected}" in msg
    if case.record is not None:
        assert f"record {case.record}" in msg


def test_the_valid_tiny_inputs_are_accepted(tmp_path):
    """The table's base inputs are valid: each row fails because of its one change."""
    from pipeline.knowledge.conceptnet import load_knowledge

    t = import_tiny(tmp_path / "r2r", fgr2r=lambda recs: None, rooms=lambda files: None)
    assert len(t["paths"]) == 2 and len(t["instructions"]) == 3 and t["viewpoints"]["room"].notna().all()
    assert read_glove(tmp_path, GLOVE_OK).dim == 3
    assert len(read_conceptnet_json(tmp_path, {"bed": [_edge()]})) == 1
    assert len(read_tsv_rows(tmp_path, [_tsv_line(SCAN, "vp0", _feats())])) == 1
    assert len(read_h5_rows(tmp_path, {f"{SCAN}_vp0": _feats(d=8), f"{SCAN}_vp1": _feats(d=8)})) == 2
    assert len(load_knowledge(["shipped"])) > 0
    from pipeline.perception import reverie
    from pipeline.perception import skybox as sb

    data = write_dataset(tmp_path / "rev", reverie={})
    boxes, counts = reverie.read_scan_boxes(data / "REVERIE" / "BBox", SCAN, t["viewpoints"])
    assert len(boxes) == 3 and counts["files"] == 1
    assert len(reverie.read_objpos(data / "REVERIE" / "objpos.json", [SCAN])[SCAN][0]) == 2
    assert len(reverie.read_category_mapping(data / "matterport" / "category_mapping.tsv")) == 2
    sky = write_skyboxes(tmp_path / "scans")
    assert sb.read_skybox(sky, SCAN, "vp0").rgb.shape == (SKY_FACE, 6 * SKY_FACE, 3)
    assert sb.read_skybox(write_skyboxes(tmp_path / "small", small_only=True), SCAN, "vp0", rgb="small").depth.dtype \
        == np.uint16


@pytest.mark.parametrize("profile", [None, "configs/paper.cfg", "configs/r2r.cfg"])
def test_the_shipped_configurations_are_in_range(profile):
    """No false alarms: luigi.cfg and every profile pass the range checks."""
    import tasks  # noqa: F401
    from dag.config_check import check_config

    repo = Path(__file__).resolve().parents[1]
    with luigi_config(repo / "luigi.cfg"), luigi_config(repo / profile if profile else None):
        assert check_config() > 50


# ----------------------------------------------------------------------------- through luigi.build
@contextlib.contextmanager
def stage_root(tmp: Path, cfg: str):
    """A temporary artifact root and configuration for in-process ``luigi.build`` runs."""
    from luigi.task_register import Register

    import dag.stage

    p = tmp / "test.cfg"
    p.write_text(f"[dataset]\nroot = {tmp / 'artifacts'}\n" + cfg)
    Register.clear_instance_cache()  # task instances cache their fingerprints
    dag.stage._COMPLETE.clear()
    with luigi_config(p):
        try:
            yield tmp / "artifacts"
        finally:
            Register.clear_instance_cache()
            dag.stage._COMPLETE.clear()


def build_fails(task) -> list[BaseException]:
    """Run ``task`` with luigi.build; assert the run failed; return the exceptions raised."""
    import luigi
    from luigi.execution_summary import LuigiStatusCode

    errors: list[BaseException] = []

    def record(t, exc):
        errors.append(exc)

    events = (luigi.Event.FAILURE, luigi.Event.BROKEN_TASK)
    for ev in events:
        luigi.Task.event_handler(ev)(record)
    try:
        res = luigi.build([task], local_scheduler=True, detailed_summary=True, log_level="CRITICAL")
    finally:
        for ev in events:
            luigi.Task._event_callbacks[luigi.Task][ev].discard(record)
    # FAILED is what [retcode] task_failed (30 in luigi.cfg) reports; SCHEDULING_FAILED is scheduling_error
    assert not res.scheduling_succeeded and res.status in (LuigiStatusCode.FAILED,
                                                          LuigiStatusCode.SCHEDULING_FAILED), res.summary_text
    return errors


def r2r_cfg(data: Path, extra: str = "") -> str:
    return f"name = r2r\ndata_dir = {data}\n[ImportDataset]\nsplits = [\"train\"]\n{extra}"


def _nan_glove(tmp):
    # vp0 is in the living room (label 6): its obj-in-room triple reads this (broken) vector
    return glove_file(tmp, ["in 0.1 0.2 0.3", "living 0.2 nan 0.0", "room 0.3 0.3 0.3", "bed 0.1 0.1 0.2"])


def _bad_edges(tmp):
    p = tmp / "edges.json"
    p.write_text(json.dumps({"bed": [_edge(weight=nan)]}))
    return p


def _tsv_35_views(tmp):
    p = tmp / "ResNet-152-imagenet.tsv"
    p.write_text(_tsv_line(SCAN, "vp0", _feats(n=35)) + "\n")
    return p


def _h5_nan(tmp):
    p = tmp / "features.h5"
    with h5py.File(p, "w") as f:
        f.create_dataset(f"{SCAN}_vp0", data=_feats(d=8, nan=True))
    return p


REVERIE_CFG = "[PrecomputeBoxes]\nbackend = reverie\n"
# KnowledgeTriples on real R2R reads REVERIE's objects (PrecomputeBoxes / LiftBoxes backend reverie)
KNOWLEDGE_OK = {"rooms": lambda files: None, "reverie": {}}

# (id, data-dir mutations, extra config (a function of tmp), the stage to build (a function of
#  the tasks module), the stage directory that must not exist, the stages that must exist, the
#  error's file and field)
STAGE_CASES = [
    ("import-r2r-missing-key", {"r2r": _del(0, "instructions")}, lambda tmp: "", lambda t: t.ImportDataset(),
     "import", [], "R2R_train.json", "instructions"),
    ("import-connectivity-pose", {"conn": _scale_pose(1, [2.0, 2.0, 2.0])}, lambda tmp: "",
     lambda t: t.ImportDataset(), "import", [], f"{SCAN}_connectivity.json", "pose"),
    ("import-room-label", {"rooms": lambda f: f.update({"train_room_pano_label.txt": "6\n6\n13\n12\n"})},
     lambda tmp: "", lambda t: t.ImportDataset(), "import", [], "train_room_pano_label.txt", "label"),
    ("triples-glove-nan", KNOWLEDGE_OK,
     lambda tmp: REVERIE_CFG + f"[KnowledgeTriples]\nglove_source = {_nan_glove(tmp)}\n",
     lambda t: t.KnowledgeTriples(), "triples", ["import", "lift"], "glove.test.txt", "vector"),
    ("triples-conceptnet-weight", KNOWLEDGE_OK,
     lambda tmp: REVERIE_CFG + f"[KnowledgeTriples]\nknowledge = [\"shipped\", \"{_bad_edges(tmp)}\"]\n",
     lambda t: t.KnowledgeTriples(), "triples", ["import", "lift"], "edges.json", "weight"),
    ("boxes-reverie-view", {"reverie": {"bbox": _set("vp0.7.visible_pos", [40])}}, lambda tmp: REVERIE_CFG,
     lambda t: t.PrecomputeBoxes(), "boxes", ["import"], f"{SCAN}_vp0.json", "visible_pos"),
    ("render-skybox-face", {}, lambda tmp: "[RenderViews]\nsource = skybox\nwidth = 32\nheight = 24\n"
     f"skybox_dir = {write_skyboxes(tmp / 'scans', faces=4)}\n", lambda t: t.RenderViews(), "render", [],
     "vp0_skybox4_sami.jpg", None),
    ("features-tsv-shape", {}, lambda tmp: f"[ViewFeatures]\nbackend = tsv\nfeatures_file = {_tsv_35_views(tmp)}\n",
     lambda t: t.ViewFeatures(), "view_features", ["import"], "ResNet-152-imagenet.tsv", "features"),
    ("features-h5-nan", {}, lambda tmp: f"[ViewFeatures]\nbackend = h5\nfeatures_file = {_h5_nan(tmp)}\n",
     lambda t: t.ViewFeatures(), "view_features", ["import"], "features.h5", "features"),
]


@pytest.mark.parametrize("case", STAGE_CASES, ids=[c[0] for c in STAGE_CASES])
def test_bad_input_fails_the_stage_and_leaves_no_artifact(case, tmp_path):
    import tasks

    _, mutations, extra, make, stage, upstream, file, field = case
    data = write_dataset(tmp_path, **mutations)
    with stage_root(tmp_path, r2r_cfg(data, extra(tmp_path))) as root:
        errors = build_fails(make(tasks))
    ds = root / "r2r"
    assert [type(e) for e in errors if isinstance(e, InputError)], errors
    e = next(e for e in errors if isinstance(e, InputError))
    assert e.file.endswith(file) and e.field == field, str(e)
    assert not (ds / stage).exists()
    assert not list(ds.glob(f"{stage}_shards/*/_stage.json"))
    assert all((ds / u / "_stage.json").is_file() for u in upstream)
    assert not list(ds.glob(".tmp-*"))


def test_an_out_of_range_value_fails_its_stage_and_leaves_no_artifact(tmp_path):
    import tasks

    data = write_dataset(tmp_path)
    with stage_root(tmp_path, r2r_cfg(data, "[DeriveR4R]\nsplits = [\"train\"]\ndistance_threshold = -3\n")) as root:
        errors = build_fails(tasks.DeriveR4R())
    e = next(e for e in errors if isinstance(e, InputError))
    assert e.file.endswith("test.cfg") and e.record == "[DeriveR4R]" and e.field == "distance_threshold"
    assert (root / "r2r" / "import" / "_stage.json").is_file() and not (root / "r2r" / "r4r").exists()


@pytest.mark.slow  # ~25 s: builds and renders the tiny world first
def test_a_truncated_detector_checkpoint_fails_its_shard_and_leaves_no_artifact(tmp_path, detector_ckpt):
    """The checkpoint kind through luigi.build: PrecomputeBoxes on the tiny embedded world with a
    user checkpoint cut in half (BuildWorld and the scan's render run first and stay)."""
    import tasks
    from pipeline_env import TINY_WORLD
    from tasks.world import world_scans

    bad = _truncated(detector_ckpt["path"], tmp_path / "detector.pt")
    with stage_root(tmp_path, TINY_WORLD) as root:
        scan = world_scans()[0]
        errors = build_fails(tasks.PrecomputeBoxesScan(scan=scan, backend="detector", checkpoint=str(bad)))
    e = next(e for e in errors if isinstance(e, InputError))
    assert e.file == str(bad) and "a torch.save'd detector checkpoint" in e.expected
    ds = root / "synthetic"
    assert (ds / "world" / "_stage.json").is_file() and (ds / "render_shards" / scan / "_stage.json").is_file()
    assert not (ds / "boxes_shards" / scan).exists() and not list(ds.rglob(".tmp-*"))
