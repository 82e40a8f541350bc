"""ImportDataset readers: counts on the real data, FGR2R parsing, geometry, bad input, round trip."""
from __future__ import annotations

import ast
import json
import math
import pickle
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.dataset.connectivity import ROOM_NAMES, read_connectivity, read_room_labels
from pipeline.dataset.importer import ARROW_SCHEMAS, import_dataset
from pipeline.errors import InputError
from pipeline.dataset.r2r_json import chunk_view_problem, read_fgr2r, read_r2r, write_r2r

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
needs_data = pytest.mark.skipif(not (DATA / "R2R").is_dir(), reason="../shared/data not present")
SPLITS = ["train", "val_seen", "val_unseen"]


@pytest.fixture(scope="module")
def real():
    if not (DATA / "R2R").is_dir():
        pytest.skip("../shared/data not present")
    return import_dataset(DATA, SPLITS)


# ---------------------------------------------------------------- real data

@needs_data
def test_real_counts(real):
    paths, instr = real["paths"], real["instructions"]
    assert paths.groupby("split").size().to_dict() == {"train": 4675, "val_seen": 340, "val_unseen": 783}
    assert instr.groupby("split").size().to_dict() == {"train": 14039, "val_seen": 1021, "val_unseen": 2349}
    assert real["viewpoints"]["scan"].nunique() == 90
    for name, df in real.items():
        assert list(df.columns) == [f.name for f in ARROW_SCHEMAS[name]]
    # instr_id is "{path_id}_{k}" and unique per split
    assert not instr.duplicated(["split", "instr_id"]).any()
    assert (instr["instr_id"].str.rsplit("_", n=1).str[0].astype("int64") == instr["path_id"]).all()


@needs_data
def test_real_path_viewpoints_in_graph(real):
    # Independent of the importer's own check: explode and join.
    ex = real["paths"][["scan", "path"]].explode("path").rename(columns={"path": "viewpoint"})
    vps = real["viewpoints"][["scan", "viewpoint", "included"]]
    joined = ex.merge(vps, on=["scan", "viewpoint"], how="left", indicator=True)
    assert len(joined) == len(ex) == 34802
    assert (joined["_merge"] == "both").all()
    assert joined["included"].all()


@needs_data
def test_real_fgr2r_record(real):
    ins = real["instructions"].set_index(["split", "instr_id"])
    r = ins.loc[("val_seen", "5593_0")]
    assert r["sub_instructions"] == ["exit the bedroom", "cross the room to the left",
                                     "and stop near the room divider on the left"]
    assert r["chunk_view"] == [[1, 3], [3, 4], [4, 5]]
    assert ins.loc[("val_seen", "5593_1"), "chunk_view"] == [[1, 4], [4, 5], [5, 5]]
    assert ins.loc[("val_seen", "5593_2"), "sub_instructions"][-1] == \
        "and stop next to the chair and circle in the floor"
    # train has no FGR2R file: unknown chunks
    tr = real["instructions"][real["instructions"]["split"] == "train"]
    assert tr["chunk_view"].isna().all() and (tr["sub_instructions"].map(len) == 0).all()
    # the one val_seen path with 4 instructions: the 4th is not annotated
    vs = real["instructions"][real["instructions"]["split"] == "val_seen"]
    fourth = vs[vs["instr_id"].str.endswith("_3")]
    assert len(fourth) == 1 and fourth["chunk_view"].isna().all()
    assert vs["chunk_view"].notna().sum() == 1020


@needs_data
def test_real_rooms_attached(real):
    vp = real["viewpoints"].set_index(["scan", "viewpoint"])
    assert vp["room"].notna().sum() == 7482
    assert vp.loc[("17DRP5sb8fy", "00ebbf3782c64d74aaf7dd39cd561175"), "room"] == "bathroom"  # label 10
    assert set(vp["room"].dropna()) <= set(ROOM_NAMES.values())


@needs_data
def test_edge_geometry_hand_checked():
    _, e = read_connectivity(DATA / "connectivity", ["17DRP5sb8fy"])
    e = e.set_index(["src", "dst"])
    src = "10c252c90fa24ef3b698c6f54d984c5c"  # at (-5.48891, 1.4484, 1.53509)
    # -> 77a1a119 at (-4.3338, 1.46842, 1.53345): almost due +x, i.e. heading just under pi/2
    r = e.loc[(src, "77a1a11978b04e9cbf74914c98578ab8")]
    assert r["heading"] == pytest.approx(1.553466, abs=1e-5)
    assert r["elevation"] == pytest.approx(-0.0014196, abs=1e-6)
    assert r["distance"] == pytest.approx(1.155285, abs=1e-5)
    # -> 6800f98e at (-6.38498, 2.09479, 0.687292): north-west and down the stairs
    r = e.loc[(src, "6800f98e9e67463e9928a4253253bc2f")]
    assert r["heading"] == pytest.approx(2 * math.pi - math.atan2(0.89607, 0.64639), abs=1e-5)
    assert r["heading"] == pytest.approx(5.337308, abs=1e-5)
    assert r["elevation"] == pytest.approx(-0.654495, abs=1e-5)
    assert r["distance"] == pytest.approx(1.392667, abs=1e-5)
    # reverse edge: opposite heading, negated elevation
    back = e.loc[("6800f98e9e67463e9928a4253253bc2f", src)]
    assert back["heading"] == pytest.approx(r["heading"] - math.pi, abs=1e-9)
    assert back["elevation"] == pytest.approx(-r["elevation"], abs=1e-12)


def _pose(x, y, z):
    return [1, 0, 0, x, 0, 1, 0, y, 0, 0, 1, z, 0, 0, 0, 1]


def test_heading_convention_synthetic(tmp_path):
    # Centre with neighbours north (+y), east (+x), south, west, and one excluded viewpoint.
    pts = {"c": (0, 0, 1.5), "n": (0, 2, 1.5), "e": (2, 0, 1.5), "s": (0, -2, 3.5), "w": (-2, 0, 1.5),
           "x": (1, 1, 1.5)}
    names = list(pts)
    recs = []
    for a in names:
        unob = [(a == "c") != (b == "c") for b in names]  # star graph around c (x included in the flags)
        recs.append({"image_id": a, "pose": _pose(*pts[a]), "included": a != "x", "visible": unob,
                     "unobstructed": unob, "height": 1.5})
    (tmp_path / "scanA_connectivity.json").write_text(json.dumps(recs))
    v, e = read_connectivity(tmp_path)
    assert len(v) == 6 and v["room"].isna().all() and v.set_index("viewpoint").loc["x", "included"] == False  # noqa: E712
    e = e.set_index(["src", "dst"])
    assert len(e) == 8  # c<->n,e,s,w; nothing to/from the excluded x
    assert e.loc[("c", "n"), "heading"] == pytest.approx(0.0)
    assert e.loc[("c", "e"), "heading"] == pytest.approx(math.pi / 2)
    assert e.loc[("c", "s"), "heading"] == pytest.approx(math.pi)
    assert e.loc[("c", "w"), "heading"] == pytest.approx(3 * math.pi / 2)
    assert e.loc[("c", "s"), "elevation"] == pytest.approx(math.pi / 4)
    assert e.loc[("s", "c"), "elevation"] == pytest.approx(-math.pi / 4)
    assert e.loc[("c", "s"), "distance"] == pytest.approx(math.sqrt(8))
    assert ((e["heading"] >= 0) & (e["heading"] < 2 * math.pi)).all()


# ---------------------------------------------------------------- bad input

@pytest.fixture
def small(tmp_path):
    """A flat embedded-world-style directory: 4 val_seen paths and the graphs of their scans."""
    if not (DATA / "R2R").is_dir():
        pytest.skip("../shared/data not present")
    fg = json.loads((DATA / "FGR2R" / "FGR2R_val_seen.json").read_text())[:4]
    scans = sorted({r["scan"] for r in fg})
    (tmp_path / "connectivity").mkdir()
    for s in scans:
        shutil.copy(DATA / "connectivity" / f"{s}_connectivity.json", tmp_path / "connectivity")
    (tmp_path / "connectivity" / "scans.txt").write_text("\n".join(scans) + "\n")
    r2r = [{k: r[k] for k in ("distance", "scan", "path_id", "path", "heading", "instructions")} for r in fg]
    (tmp_path / "R2R_val_seen.json").write_text(json.dumps(r2r))
    return tmp_path, r2r, fg


def _expect(exc, file, record, field):
    e = exc.value
    assert Path(e.file).name == file, str(e)
    assert e.record == record, str(e)
    assert e.field == field, str(e)
    assert file in str(e)


def test_small_ok_both_formats(small):
    d, r2r, fg = small
    out = import_dataset(d, ["val_seen"])  # flat R2R
    assert len(out["paths"]) == 4 and out["instructions"]["chunk_view"].isna().all()
    (d / "FGR2R_val_seen.json").write_text(json.dumps(fg))
    seen = []
    out = import_dataset(d, ["val_seen"], progress=lambda m, f: seen.append(f))  # flat FGR2R wins
    assert out["instructions"]["chunk_view"].notna().all()
    assert seen == sorted(seen) and seen[-1] == 1.0 and len(seen) >= 3
    assert out["viewpoints"]["room"].isna().all()  # no rooms/ here
    # nested layout under custom sub-directory names, FGR2R from its own directory
    (d / "json").mkdir()
    shutil.move(d / "R2R_val_seen.json", d / "json" / "R2R_val_seen.json")
    shutil.move(d / "FGR2R_val_seen.json", d / "FGR2R_val_seen.json.bak")
    with pytest.raises(FileNotFoundError, match="R2R_val_seen.json"):
        import_dataset(d, ["val_seen"])
    out = import_dataset(d, ["val_seen"], r2r_subdir="json")
    assert out["instructions"]["chunk_view"].isna().all()
    (d / "fg").mkdir()
    shutil.move(d / "FGR2R_val_seen.json.bak", d / "fg" / "FGR2R_val_seen.json")
    out = import_dataset(d, ["val_seen"], r2r_subdir="json", fgr2r_dir=d / "fg")
    assert out["instructions"]["chunk_view"].notna().all()
    with pytest.raises(ValueError, match="plain name"):
        import_dataset(d, ["../val_seen"])


def test_bad_malformed_json(small):
    d, _, _ = small
    (d / "R2R_val_seen.json").write_text('[{"distance": 1.0, "scan": "x",\n "path_id": }]')
    with pytest.raises(InputError) as exc:
        import_dataset(d, ["val_seen"])
    _expect(exc, "R2R_val_seen.json", "line 2 column 13", None)
    scan = (d / "connectivity" / "scans.txt").read_text().split()[0]
    (d / "connectivity" / f"{scan}_connectivity.json").write_text("[{]")
    with pytest.raises(InputError, match="connectivity.json: record line 1 column 3"):
        import_dataset(d, ["val_seen"])


def test_bad_missing_field(small):
    d, r2r, _ = small
    del r2r[2]["heading"]
    (d / "R2R_val_seen.json").write_text(json.dumps(r2r))
    with pytest.raises(InputError) as exc:
        import_dataset(d, ["val_seen"])
    _expect(exc, "R2R_val_seen.json", r2r[2]["path_id"], "heading")


def test_bad_missing_field_connectivity(small):
    d, _, _ = small
    scan = (d / "connectivity" / "scans.txt").read_text().split()[0]
    f = d / "connectivity" / f"{scan}_connectivity.json"
    recs = json.loads(f.read_text())
    del recs[5]["unobstructed"]
    f.write_text(json.dumps(recs))
    with pytest.raises(InputError) as exc:
        import_dataset(d, ["val_seen"])
    _expect(exc, f.name, recs[5]["image_id"], "unobstructed")


def test_bad_viewpoint_not_in_graph(small):
    d, r2r, _ = small
    r2r[1]["path"][2] = "0" * 32
    (d / "R2R_val_seen.json").write_text(json.dumps(r2r))
    with pytest.raises(InputError) as exc:
        import_dataset(d, ["val_seen"])
    _expect(exc, "R2R_val_seen.json", r2r[1]["path_id"], "path[2]")
    assert "0" * 32 in str(exc.value)


def test_bad_hop_not_an_edge(small):
    d, r2r, _ = small
    p = r2r[0]["path"]
    r2r[0]["path"] = [p[0], p[-1]]  # same scan, real viewpoints, but not adjacent
    (d / "R2R_val_seen.json").write_text(json.dumps(r2r))
    with pytest.raises(InputError) as exc:
        import_dataset(d, ["val_seen"])
    _expect(exc, "R2R_val_seen.json", r2r[0]["path_id"], "path[1]")
    assert len(import_dataset(d, ["val_seen"], check_hops=False)["paths"]) == 4


@pytest.mark.parametrize("bad", ["../17DRP5sb8fy", "a/b", "x.json", "", "scan id"])
def test_bad_scan_id(small, bad):
    d, r2r, _ = small
    r2r[3]["scan"] = bad
    (d / "R2R_val_seen.json").write_text(json.dumps(r2r))
    with pytest.raises(InputError) as exc:
        import_dataset(d, ["val_seen"])
    _expect(exc, "R2R_val_seen.json", r2r[3]["path_id"], "scan")


def test_bad_scan_id_in_scans_txt(small):
    d, _, _ = small
    (d / "connectivity" / "scans.txt").write_text("17DRP5sb8fy\n../../etc/passwd\n")
    with pytest.raises(InputError) as exc:
        read_connectivity(d / "connectivity")
    _expect(exc, "scans.txt", "line 2", "scan")
    with pytest.raises(InputError, match=r"got '\.\./x'"):
        read_connectivity(d / "connectivity", scans=["ok", "../x"])
    with pytest.raises(InputError, match="ok_connectivity.json: expected the connectivity graph of scan ok"):
        read_connectivity(d / "connectivity", scans=["ok"])


def test_bad_scan_unknown(small):
    d, r2r, _ = small
    r2r[0]["scan"] = "NoSuchScan1"
    (d / "R2R_val_seen.json").write_text(json.dumps(r2r))
    with pytest.raises(InputError) as exc:
        import_dataset(d, ["val_seen"])
    _expect(exc, "R2R_val_seen.json", r2r[0]["path_id"], "scan")


def test_bad_empty_instruction(small):
    d, r2r, _ = small
    r2r[2]["instructions"][1] = "   "
    (d / "R2R_val_seen.json").write_text(json.dumps(r2r))
    with pytest.raises(InputError) as exc:
        import_dataset(d, ["val_seen"])
    _expect(exc, "R2R_val_seen.json", f"{r2r[2]['path_id']}_1", "instructions[1]")


def test_bad_duplicate_path_id(small):
    d, r2r, _ = small
    r2r[3]["path_id"] = r2r[1]["path_id"]
    (d / "R2R_val_seen.json").write_text(json.dumps(r2r))
    with pytest.raises(InputError) as exc:
        import_dataset(d, ["val_seen"])
    _expect(exc, "R2R_val_seen.json", r2r[1]["path_id"], "path_id")


def _spans_case(fg, rec, k, spans):
    fg[rec]["chunk_view"][k] = spans
    return fg


@pytest.mark.parametrize("make", [
    lambda n: [[2, 2]] + [[2, n]] * 2,              # does not start at 1
    lambda n: [[1, 2], [2, 3], [3, n - 1]],         # does not end at len(path)
    lambda n: [[1, 3], [1, 2], [2, n]],             # not monotone
    lambda n: [[1, 2], [2, 3], [3, n + 1]],         # out of bounds
    lambda n: [[1, 2], [2, n]],                     # one span short of the 3 sub-instructions
    lambda n: [[1, 1], [3, 3], [3, n]],             # gap: viewpoint 2 uncovered
    lambda n: [[1, 2], [3, 2], [2, n]],             # start > end
    lambda n: [[1, 2], [2, 3], [3, "end"]],         # not integers
])
def test_bad_chunk_view(small, make):
    d, _, fg = small
    n = len(fg[1]["path"])
    assert len(ast.literal_eval(fg[1]["new_instructions"])[2]) == 3
    fg[1]["chunk_view"][2] = make(n)
    (d / "FGR2R_val_seen.json").write_text(json.dumps(fg))
    with pytest.raises(InputError) as exc:
        import_dataset(d, ["val_seen"])
    _expect(exc, "FGR2R_val_seen.json", f"{fg[1]['path_id']}_2", "chunk_view[2]")


def test_bad_new_instructions(small):
    d, _, fg = small
    fg[0]["new_instructions"] = "[[['walk', 'on']], [[" + "'"
    (d / "FGR2R_val_seen.json").write_text(json.dumps(fg))
    with pytest.raises(InputError) as exc:
        read_fgr2r(d / "FGR2R_val_seen.json", "val_seen")
    _expect(exc, "FGR2R_val_seen.json", fg[0]["path_id"], "new_instructions")


def test_chunk_view_rules():
    assert chunk_view_problem([[1, 3], [3, 4], [4, 5]], 3, 5) is None
    assert chunk_view_problem([[1, 2], [3, 5]], 2, 5) is None      # adjacent, no shared viewpoint
    assert chunk_view_problem([[1, 5], [5, 5]], 2, 5) is None      # a final "stop" chunk
    assert chunk_view_problem([[1, 5]], 2, 5) is not None
    assert chunk_view_problem([[True, 5]], 1, 5) is not None


def test_input_error_message_and_pickle():
    e = InputError("a/R2R_x.json", "12_0", "instructions[0]", "a non-empty instruction", "")
    assert str(e) == "a/R2R_x.json: record 12_0: field 'instructions[0]': expected a non-empty instruction, got ''"
    assert isinstance(e, ValueError)
    e2 = pickle.loads(pickle.dumps(e))
    assert (e2.file, e2.record, e2.field, e2.expected, e2.got, str(e2)) == \
        (e.file, e.record, e.field, e.expected, e.got, str(e))
    e3 = pickle.loads(pickle.dumps(InputError("f", None, None, "valid JSON")))
    assert str(e3) == "f: expected valid JSON"


# ---------------------------------------------------------------- rooms

@needs_data
def test_rooms_matterport_and_table(tmp_path):
    r = read_room_labels(DATA / "rooms")
    assert len(r) == 7482 and list(r.columns) == ["scan", "viewpoint", "room"]
    assert not r.duplicated(["scan", "viewpoint"]).any()
    world = pd.DataFrame({"scan": ["house_0001", "house_0001"], "viewpoint": ["v0", "v1"],
                          "room_id": [3, 4], "room": ["kitchen", "living room"]})
    (tmp_path / "ground_truth").mkdir()
    world.to_parquet(tmp_path / "ground_truth" / "viewpoint_rooms.parquet")
    t = read_room_labels(tmp_path / "ground_truth" / "viewpoint_rooms.parquet")
    assert t.to_dict("list") == {"scan": ["house_0001"] * 2, "viewpoint": ["v0", "v1"],
                                 "room": ["kitchen", "living room"]}
    assert read_room_labels(tmp_path / "ground_truth").equals(t)
    world.drop(columns="room_id").to_csv(tmp_path / "rooms.tsv", sep="\t", index=False)
    assert read_room_labels(tmp_path / "rooms.tsv").equals(t)


@needs_data
def test_rooms_bad(tmp_path):
    shutil.copy(DATA / "rooms" / "test_room_pano_image.txt", tmp_path)
    labels = (DATA / "rooms" / "test_room_pano_label.txt").read_text().splitlines()
    (tmp_path / "test_room_pano_label.txt").write_text("\n".join(labels[:-1]) + "\n")
    with pytest.raises(InputError, match="test_room_pano_label.txt"):
        read_room_labels(tmp_path)
    labels[7] = "13"
    (tmp_path / "test_room_pano_label.txt").write_text("\n".join(labels) + "\n")
    with pytest.raises(InputError) as exc:
        read_room_labels(tmp_path)
    _expect(exc, "test_room_pano_label.txt", "line 8", "label")


# ---------------------------------------------------------------- writing

@needs_data
def test_write_r2r_round_trip(tmp_path, real):
    src = DATA / "R2R" / "R2R_val_unseen.json"
    p, i = read_r2r(src, "val_unseen")
    out = write_r2r(p, i.sample(frac=1.0, random_state=0), tmp_path / "R2R_val_unseen.json")
    assert json.loads(out.read_text()) == json.loads(src.read_text())  # exact, key for key
    assert not list(tmp_path.glob(".*.tmp"))
    # FGR2R with chunks, going through Parquet as a downstream stage would
    paths = real["paths"][real["paths"]["split"] == "val_seen"]
    instr = real["instructions"][real["instructions"]["split"] == "val_seen"]
    pq.write_table(pa.Table.from_pandas(instr, schema=ARROW_SCHEMAS["instructions"], preserve_index=False),
                   tmp_path / "i.parquet")
    instr_pq = pd.read_parquet(tmp_path / "i.parquet")
    write_r2r(paths, instr_pq, tmp_path / "FGR2R_val_seen.json", with_chunks=True)
    p2, i2 = read_fgr2r(tmp_path / "FGR2R_val_seen.json", "val_seen")
    pd.testing.assert_frame_equal(p2, paths.reset_index(drop=True))
    pd.testing.assert_frame_equal(i2, instr.reset_index(drop=True))
    with pytest.raises(ValueError, match="no instructions"):
        write_r2r(paths, instr[instr["path_id"] != paths["path_id"].iloc[0]], tmp_path / "x.json")
    assert not (tmp_path / "x.json").exists()


@needs_data
def test_parquet_schemas(tmp_path, real):
    for name, df in real.items():
        t = pa.Table.from_pandas(df.head(50), schema=ARROW_SCHEMAS[name], preserve_index=False)
        pq.write_table(t, tmp_path / f"{name}.parquet")
        back = pq.read_table(tmp_path / f"{name}.parquet")
        assert back.schema.equals(ARROW_SCHEMAS[name], check_metadata=False)
        assert back.num_rows == 50
