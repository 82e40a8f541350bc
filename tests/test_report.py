"""Report (Markdown + self-contained HTML) and trajectory maps, on small hand-made inputs."""
import base64
import io
import re

import numpy as np
import pandas as pd
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from PIL import Image

from pipeline.errors import InputError
from pipeline.report.maps import draw_trajectory, trajectory_png
from pipeline.report import ReportInputs, build_report, published_scores
from pipeline.report.published import WITHHELD_REFERRAL, label

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def grid_house(scan="toyscan", n=4):
    """n x n grid of viewpoints 2 m apart, 4-neighbour edges both ways, two rooms."""
    ij = [(i, j) for i in range(n) for j in range(n)]
    vp = pd.DataFrame({"scan": scan, "viewpoint": [f"v{i}{j}" for i, j in ij],
                       "x": [2.0 * i for i, _ in ij], "y": [2.0 * j for _, j in ij], "z": 0.0, "height": 1.5,
                       "included": True, "room": ["kitchen" if i < n // 2 else None for i, _ in ij]})
    rows = []
    for i, j in ij:
        for di, dj in ((1, 0), (0, 1)):
            if i + di < n and j + dj < n:
                a, b = f"v{i}{j}", f"v{i + di}{j + dj}"
                rows += [(scan, a, b, 2.0), (scan, b, a, 2.0)]
    edges = pd.DataFrame(rows, columns=["scan", "src", "dst", "distance"])
    rooms = pd.DataFrame({"scan": [scan, scan], "room_id": [0, 1], "type": ["kitchen", "hallway"],
                          "x0": [-1.0, 3.0], "y0": [-1.0, -1.0], "x1": [3.0, 7.0], "y1": [7.0, 7.0]})
    return vp, edges, rooms


PATH = ["v00", "v01", "v11", "v21", "v22"]


def scores_df():
    rows = []
    for model, base in (("sas_tf", 0.25), ("baseline", 0.2)):
        for split in ("val_seen", "val_unseen"):
            for metric, v in (("BLEU-1", base + 0.4), ("BLEU-4", base + 0.003), ("METEOR", base),
                              ("ROUGE-L", base + 0.2), ("CIDEr", base + 0.15)):
                n = 340 if split == "val_seen" else 783
                # the Scorer's note: what every value of the split shares (said once under the table)
                rows.append((model, split, metric, v, n, f"tokenizer=r2r; {n} paths, {3 * n} references"))
            rows.append((model, split, "SPICE", np.nan, 340 if split == "val_seen" else 783,
                         f"tokenizer=r2r; {n} paths, {3 * n} references; SPICE not computed: "
                         "SPICE needs the Stanford CoreNLP 3.6.0 jars, not found"))
    return pd.DataFrame(rows, columns=["model", "split", "metric", "value", "n", "note"])


def train_log():
    it = np.arange(0, 500, 10)
    val = np.full(len(it), np.nan)
    val[::10] = np.linspace(0.1, 0.3, len(val[::10]))
    return pd.DataFrame({"iteration": it, "loss": np.exp(-it / 200), "loss_tal": 0.5 * np.exp(-it / 300),
                         "val_seen_BLEU-4": val})


def full_inputs(tmp_path, **over):
    vp, edges, rooms = grid_house()
    sc = scores_df()
    sc_path = tmp_path / "scores.parquet"
    sc.to_parquet(sc_path)
    kw = dict(
        dataset="embedded", description="embedded world renders, descriptor features, detector trained on the world",
        scores=sc_path,
        referral=pd.DataFrame([{"model": "human", "split": "val_unseen", "n_instructions": 12, "n_objects_total": 30,
                                "n_objects_mean": 2.5, "n_actions_total": 40, "n_actions_mean": 3.33,
                                "n_nonstop_total": 150, "n_nonstop_mean": 12.5},
                               {"model": "sas_tf", "split": "val_unseen", "n_instructions": 4, "n_objects_total": 7,
                                "n_objects_mean": 1.75, "n_actions_total": 9, "n_actions_mean": 2.25,
                                "n_nonstop_total": 41, "n_nonstop_mean": 10.25}]),
        train_logs={"sas_tf": train_log()},
        detection={"precision": 0.61, "recall": 0.47, "mAP": 0.33, "det_tp": np.zeros(4, bool),
                   "per_class": pd.DataFrame({"class_id": [0, 1], "class_name": ["bed", "lamp"], "n_gt": [4, 9],
                                              "precision": [0.5, np.nan], "recall": [0.25, 0.0]})},
        path_mixing={"pairs": {"ours": 5000, "paper": 162000}, "views_per_trajectory": {"ours": 7.1, "paper": 7.27}},
        ablation=pd.DataFrame([{"ablation": "#5", "model": "sas_tf", "split": "val_unseen", "metric": m, "value": v,
                                "n": 783, "note": ""} for m, v in (("SPICE", 0.2), ("CIDEr", 0.4321),
                                                                   ("METEOR", 0.2), ("ROUGE-L", 0.5),
                                                                   ("BLEU-4", 0.3))]),
        examples=[{"scan": "toyscan", "path_id": 7, "path": PATH, "split": "val_seen",
                   "human": ["walk out of the kitchen and stop by the lamp"],
                   "generated": {"sas_tf": "go straight and stop at the lamp"},
                   "landmarks": [{"x": 4.0, "y": 4.0, "label": "lamp"}]}],
        viewpoints=vp, edges=edges, rooms=rooms,
        reasons={"lifting": "LiftBoxes was not run in this test (custom reason)"},
        selection="checkpoints selected on val_seen",
    )
    kw.update(over)
    return ReportInputs(**kw)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report")
    md, html = build_report(full_inputs(tmp), tmp / "out")
    return md, html, md.read_text(), html.read_text()


def md_tables(md: str):
    """Markdown tables as lists of rows of cells."""
    tables, cur = [], []
    for line in md.splitlines():
        if line.startswith("|"):
            cur.append([c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]])
        elif cur:
            tables.append(cur)
            cur = []
    if cur:
        tables.append(cur)
    return tables


def test_files_and_headers(report):
    md, html, mdt, ht = report
    assert md.name == "report.md" and html.name == "report.html" and md.stat().st_size and html.stat().st_size
    for text in (mdt, ht):
        for header in ("Table 1 layout", "Table 2 layout", "Ablation (paper Table 3 layout)",
                       "Spatial and semantic referrals", "Provenance", "SPICE", "CIDEr", "METEOR", "ROUGE-L",
                       "BLEU-4", "BLEU-1"):
            assert header in text, header
    assert "<th colspan=\"6\">val_seen</th>" in ht  # spanning split header like the paper


def test_published_rows_labelled(report):
    _, _, mdt, ht = report
    rows = [r for t in md_tables(mdt) for r in t]
    sf = [r for r in rows if r[0] == "Speaker-Follower" and r[1] == label(1)]
    assert len(sf) == 1
    assert sf[0][2:7] == ["22.1", "43.7", "23.0", "49.5", "28.3"]  # paper Table 1, R2R ValSeen
    assert any(r[0] == "#7" and r[5] == label(3) and r[6:] == ["24.8", "43.5", "25.7", "56.5", "33.8"] for r in rows)
    assert any(r[0] == "LANA" and r[1] == label(2) for r in rows)
    assert "published (paper Table 1, with ResNet-152 + VG detector)" in ht
    assert 'class="published"' in ht
    assert WITHHELD_REFERRAL.split(" (")[0] in mdt  # the withheld table is said to be withheld


def test_our_scores_x100_with_reasons(report):
    _, _, mdt, _ = report
    rows = [r for t in md_tables(mdt) for r in t]
    ours = [r for r in rows if r[0] == "sas_tf" and r[1].startswith("this run (")]
    assert ours, "this run's row is missing"
    row = ours[0]
    assert "n = 340 / 783" in row[1]
    # columns: SPICE CIDEr METEOR ROUGE-L BLEU-4 BLEU-1 per split; values x100
    assert row[3:8] == ["40.0", "25.0", "45.0", "25.3", "65.0"]
    assert row[2].startswith("n/a [")
    marker = row[2].split()[-1]
    assert f"{marker} SPICE not computed: SPICE needs the Stanford CoreNLP 3.6.0 jars" in mdt
    abl = [r for r in rows if r[0] == "#5" and r[5].startswith("this run")]
    assert abl and abl[0][7] == "43.2"


def test_what_every_value_shares_is_one_line(report):
    """The tokenizer and path counts are said once under the table, not as a marker on each cell."""
    _, _, mdt, _ = report
    table1 = mdt.split("## Table 1 layout")[1].split("\n## ")[0]
    assert table1.count("Every value: val_seen tokenizer r2r; 340 paths, 1020 references; val_unseen") == 1
    assert not re.search(r"^\[[a-z]\] (CIDEr|METEOR|BLEU-4): tokenizer", table1, re.M)
    assert mdt.index("## Table 1 layout") < mdt.index("Appendix: inputs of this report")


def test_learning_curve_panels():
    from pipeline.figures import curve_panels

    log = pd.DataFrame({"iteration": [0, 1], "loss": [3.0, 2.0], "lm": [1.0, 0.9], "val_seen_loss": [1.2, None],
                        "val_seen_bleu4": [0.3, None], "heldout_reward_acc": [0.6, None], "reward_human": [0.5, 0.6],
                        "grad_norm": [1.0, 1.1], "val_seen_pano_g_std": [0.4, None], "sec_per_it": [0.1, 0.1]})
    panels = dict(curve_panels(log, "log"))
    assert panels == {"training loss": ["loss", "lm"], "validation loss": ["val_seen_loss"],
                      "validation metrics": ["val_seen_bleu4"], "reward accuracy": ["heldout_reward_acc"],
                      "rewards": ["reward_human"], "gradients": ["grad_norm"],
                      "view attention": ["val_seen_pano_g_std"]}


def test_no_cell_without_a_reason(report):
    _, _, mdt, _ = report
    for t in md_tables(mdt):
        for r in t[2:]:
            assert all(c for c in r), r
            for c in r:
                m = re.search(r"\[([a-z]|n\d+)\]$", c)
                if c.startswith(("n/a", "n/p", "—")):
                    assert m, c
                if m:  # each marker is explained under its table
                    assert re.search(rf"^\[{m.group(1)}\] \S", mdt, re.M), c


def test_missing_inputs_say_why(report):
    _, _, mdt, ht = report
    assert "**Box lifting: missing.** LiftBoxes was not run in this test (custom reason)" in mdt
    assert "only the embedded world has" not in mdt.split("Box lifting")[1].split("\n")[2]
    assert "Sub-instruction alignment: missing.** no alignment accuracy was given" in mdt
    assert "ARL learning curves: missing." in mdt
    assert "R4R" in mdt and "no R4R scores were given" in mdt
    assert 'class="missing"' in ht


def test_artifact_path_that_does_not_exist(tmp_path):
    inp = full_inputs(tmp_path, scores=tmp_path / "nope" / "scores.parquet", ablation=None, train_logs=None,
                      examples=None)
    md, _ = build_report(inp, tmp_path / "out")
    t = md.read_text()
    assert "does not exist" in t and "nope/scores.parquet" in t
    assert "Speaker-Follower" in t  # published reference rows are still shown


def test_images_embedded_and_written(report):
    md, _, mdt, ht = report
    blobs = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', ht)
    assert len(blobs) == 2  # one learning curve, one example map
    for b in blobs:
        png = base64.b64decode(b)
        assert png.startswith(PNG_MAGIC)
        assert Image.open(io.BytesIO(png)).size[0] > 100
    for name in re.findall(r"\]\((figures/[^)]+\.png)\)", mdt):
        assert (md.parent / name).read_bytes().startswith(PNG_MAGIC)
    assert "walk out of the kitchen and stop by the lamp" in ht and "go straight and stop at the lamp" in ht
    assert "<script" not in ht and "http" not in ht.split("<body>")[1]  # self-contained


def test_report_is_deterministic(tmp_path):
    a = build_report(full_inputs(tmp_path), tmp_path / "a")
    b = build_report(full_inputs(tmp_path), tmp_path / "b")
    assert a[0].read_bytes() == b[0].read_bytes() and a[1].read_bytes() == b[1].read_bytes()


def test_bad_scores_raise(tmp_path):
    bad = scores_df().drop(columns=["metric"])
    with pytest.raises(InputError, match="metric"):
        build_report(full_inputs(tmp_path, scores=bad), tmp_path / "out")
    bad = scores_df().astype({"value": object})
    bad.loc[0, "value"] = "high"
    with pytest.raises(InputError, match="record sas_tf/val_seen/BLEU-1: field 'value'"):
        build_report(full_inputs(tmp_path, scores=bad), tmp_path / "out")
    dup = pd.concat([scores_df(), scores_df().iloc[:1]])
    with pytest.raises(InputError, match="one row per model"):
        build_report(full_inputs(tmp_path, scores=dup), tmp_path / "out")


def test_log_without_iteration_raises(tmp_path):
    with pytest.raises(InputError, match="iteration"):
        build_report(full_inputs(tmp_path, train_logs={"m": pd.DataFrame({"loss": [1.0, 0.5]})}), tmp_path / "o")


def test_published_tables_consistent():
    """Transcription check: the paper's ablation rows #5 / #7 are its SAS_TF / SAS_ARL+TF ValUnseen rows."""
    p = published_scores()
    t1 = p[(p.table == 1) & (p.split == "val_unseen")]
    t3 = p[p.table == 3]
    for aid, method in (("#5", "SAS_TF (paper)"), ("#7", "SAS_ARL+TF (paper)")):
        a = t3[t3.method == aid].set_index("metric")["value"]
        b = t1[t1.method == method].set_index("metric")["value"]
        assert a.sort_index().equals(b.sort_index())
    assert set(p[p.table == 2]["metric"]) == {"SPICE", "CIDEr", "METEOR", "ROUGE-L"}
    assert len(p) == 6 * 2 * 5 + 6 * 2 * 4 + 7 * 5
    assert (p["label"].str.startswith("published (paper Table")).all()


# ------------------------------------------------------------------------------ maps

def test_map_png_deterministic_and_written(tmp_path):
    vp, edges, rooms = grid_house()
    lm = pd.DataFrame({"x": [4.0], "y": [4.0], "label": ["lamp"]})
    a = trajectory_png(vp, edges, PATH, landmarks=lm, title="toy", rooms=rooms)
    b = trajectory_png(vp, edges, PATH, landmarks=lm, title="toy", rooms=rooms)
    assert a.startswith(PNG_MAGIC) and len(a) > 5000 and a == b
    out = draw_trajectory(tmp_path / "m" / "map.png", vp, edges, PATH, landmarks=lm, title="toy", rooms=rooms)
    assert out.read_bytes() == a
    other = trajectory_png(vp, edges, ["v33", "v32", "v22", "v12", "v02"], landmarks=lm, title="toy", rooms=rooms)
    pa = np.asarray(Image.open(io.BytesIO(a)).convert("RGB"), dtype=int)
    pb = np.asarray(Image.open(io.BytesIO(other)).convert("RGB"), dtype=int)
    assert pa.shape == pb.shape and (np.abs(pa - pb).sum(axis=2) > 0).mean() > 0.003  # the path is drawn


def test_map_on_axes_and_errors():
    vp, edges, _ = grid_house()
    fig = Figure()
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    assert draw_trajectory(ax, vp, edges, PATH, extent="path") is ax
    assert len(ax.collections) >= 2 and ax.get_title().startswith("toyscan")
    with pytest.raises(InputError, match="viewpoint"):
        trajectory_png(vp, edges, ["v00", "nowhere"])
    with pytest.raises(InputError, match="'x'"):
        trajectory_png(vp.drop(columns=["x"]), edges, PATH)


def test_r4r_rows_and_ablation_by_model_name(tmp_path):
    sc = scores_df()
    r4r = sc[sc.model == "sas_tf"].assign(split=lambda d: "r4r_" + d["split"], value=lambda d: d["value"] / 2)
    abl = sc[(sc.split == "val_unseen")].assign(model=lambda d: d["model"].map({"sas_tf": "m7", "baseline": "m1"}))
    inp = full_inputs(tmp_path, scores=pd.concat([sc, r4r]), ablation=abl, ablation_models={"m7": "#7", "m1": "#1"},
                      model_labels={"sas_tf": "SAS TF (ours)"})
    md, _ = build_report(inp, tmp_path / "out")
    rows = [r for t in md_tables(md.read_text()) for r in t]
    t2 = [r for r in rows if r[0] == "SAS TF (ours)" and len(r) == 14]
    assert len(t2) == 2  # Table 1 row and Table 2 (R4R) row
    assert t2[1][3] == "20.0" and t2[0][3] == "40.0"  # CIDEr x100 (R4R values halved)
    a7 = [r for r in rows if r[0] == "#7" and r[5].startswith("this run")]
    assert a7 and "model m7" in a7[0][5] and a7[0][7] == "40.0"
    with pytest.raises(InputError, match="ablation_models"):
        build_report(full_inputs(tmp_path, ablation=abl, ablation_models={"m7": "#7"}), tmp_path / "o2")


def test_example_without_graph_says_why(tmp_path):
    md, html = build_report(full_inputs(tmp_path, viewpoints=None, train_logs=None), tmp_path / "out")
    assert "map missing: no viewpoints table was given, so trajectories cannot be drawn" in md.read_text()
    assert "data:image/png" not in html.read_text()
    assert "go straight and stop at the lamp" in md.read_text()


def test_diversity_section_from_score_rows(tmp_path):
    from pipeline.report import ReportInputs

    extra = [(m, "val_unseen", k, v, 783, "") for m, v in (("sas_tf", 0.5), ("human", 0.25))
             for k in ("mean_length", "distinct-1", "distinct-2", "unique_instructions", "rep-4")]
    scores = pd.concat([scores_df(), pd.DataFrame(extra, columns=scores_df().columns)], ignore_index=True)
    md, _ = build_report(ReportInputs(dataset="r2r", scores=scores), tmp_path / "out")
    tables = md_tables(md.read_text())
    div = [t for t in tables if t[0][:3] == ["Speaker", "Split", "Mean length"]]
    assert len(div) == 1 and [r[0] for r in div[0][2:]] == ["human", "sas_tf"]
    assert div[0][2][2:] == ["0.25"] * 5
    # the humans have no scores: no Table 1 row for them
    assert not any(r[0] == "human" for t in tables if t[0][0] == "Method" for r in t)
    md2, _ = build_report(ReportInputs(dataset="r2r", scores=scores_df()), tmp_path / "out2")
    assert "Length and diversity of the generations: missing." in md2.read_text()


def test_grounding_section_from_score_rows(tmp_path):
    from pipeline.report import ReportInputs
    from pipeline.evaluation.scoring import grounding

    extra = [("sas_tf", "val_unseen", k, 0.5 if k == "first_turn" else 0.75, 783, "") for k in grounding.METRICS]
    scores = pd.concat([scores_df(), pd.DataFrame(extra, columns=scores_df().columns)], ignore_index=True)
    md, _ = build_report(ReportInputs(dataset="r2r", scores=scores), tmp_path / "out")
    tab = [t for t in md_tables(md.read_text()) if t[0][:3] == ["Speaker", "Split", "First turn"]]
    assert len(tab) == 1 and tab[0][2][:4] == ["sas_tf", "val_unseen", "0.5", "0.75"]
    md2, _ = build_report(ReportInputs(dataset="r2r", scores=scores_df()), tmp_path / "out2")
    assert "Turns, rooms and stop word against the references: missing." in md2.read_text()


def test_bootstrap_section_gives_intervals_and_verdicts(tmp_path):
    from pipeline.report import ReportInputs

    rows = [("val_unseen", "speaker_follower", "sas", "BLEU-4", 0.30, 0.33, 0.03, 0.01, 0.05, 0.002, 80, 1000),
            ("val_unseen", "speaker_follower", "sas", "CIDEr", 0.35, 0.34, -0.01, -0.08, 0.06, 0.61, 80, 1000)]
    boot = pd.DataFrame(rows, columns=["split", "model_a", "model_b", "metric", "a", "b", "delta", "lo", "hi",
                                       "p_not_better", "n", "n_boot"])
    md, _ = build_report(ReportInputs(dataset="r2r", scores=scores_df(), bootstrap=boot), tmp_path / "out")
    t = [t for t in md_tables(md.read_text()) if t[0][:3] == ["Split", "B vs A", "Metric"]]
    assert len(t) == 1
    body = t[0][2:]
    assert body[0][3:8] == ["30.0", "33.0", "+3.0", "[+1.0, +5.0]", "0.002"] and body[0][-1] == "sas better"
    assert body[1][-1] == "not resolved"
    md2, _ = build_report(ReportInputs(dataset="r2r", scores=scores_df()), tmp_path / "out2")
    assert "paired bootstrap): missing." in md2.read_text()
    with pytest.raises(InputError, match="delta"):
        build_report(ReportInputs(dataset="r2r", scores=scores_df(), bootstrap=boot.drop(columns="delta")),
                     tmp_path / "out3")


def test_html_shows_a_heading_once_and_wide_tables_scroll():
    from pipeline.report.document import Document, Table

    doc = Document("r")
    doc.h(1, "Table 1")
    doc.table(Table(["a", "b"], [["1", "2"]], caption="Table 1"))
    doc.table(Table(["a", "b"], [["3", "4"]], caption="Other"))
    page = doc.html()
    assert page.count("Table 1") == 1 and "<caption>Other</caption>" in page
    assert page.count('<div class="wide"><table>') == 2 and "overflow-x:auto" in page
    assert "**Table 1**" in doc.markdown()  # Markdown keeps its captions
