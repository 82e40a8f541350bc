"""Top-down trajectory maps of one house (report figures).

A map shows the navigation graph of the path's scan (viewpoints as dots coloured by room
where the room is known, edges as thin lines), ground-truth room rectangles when the
embedded world's rooms table is given, landmark objects, and the path as a thick arrowed
polyline from a start marker to an end marker. Viewpoints more than ``floor_band`` metres
above or below the path are faded, so a multi-storey house stays readable.

Figures are built on a bare ``matplotlib.figure.Figure`` with the Agg canvas: no pyplot
state, no global backend switch, and PNG bytes that depend only on the inputs (the PNG
"Software" tag, which names the matplotlib version, is dropped).
"""
from __future__ import annotations

import io
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.patches import FancyArrowPatch, Rectangle

from pipeline.atomic import atomic_bytes
from pipeline.figures import PNG_METADATA  # stable PNG bytes, one definition for every figure
from pipeline.errors import InputError

VIEWPOINT_COLUMNS = ("scan", "viewpoint", "x", "y")
EDGE_COLUMNS = ("scan", "src", "dst")
LANDMARK_COLUMNS = ("x", "y", "label")
ROOM_RECT_COLUMNS = ("scan", "type", "x0", "y0", "x1", "y1")


def _need(df: pd.DataFrame, columns: Sequence[str], what: str) -> None:
    if not isinstance(df, pd.DataFrame):
        raise InputError(what, None, None, f"a DataFrame with columns {list(columns)}", type(df).__name__)
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise InputError(what, None, missing[0], f"columns {list(columns)}", list(df.columns))


def _room_colours(names: Sequence[str]) -> dict[str, tuple]:
    """Stable colour per room name: sorted names over a qualitative colormap."""
    from matplotlib import colormaps

    cmap = colormaps["tab20"]
    return {n: cmap(k % cmap.N) for k, n in enumerate(sorted(names))}


def path_scan(viewpoints: pd.DataFrame, path: Sequence[str], scan: str | None = None) -> str:
    """The scan of ``path``: ``scan`` when given (checked), else the one scan holding all its viewpoints."""
    if scan is not None:
        return scan
    hit = viewpoints.loc[viewpoints["viewpoint"].isin(list(path)), ["scan", "viewpoint"]]
    per_scan = hit.groupby("scan")["viewpoint"].nunique()
    full = per_scan[per_scan == len(set(path))]
    if len(full) != 1:
        raise InputError("viewpoints", None, "scan",
                         "exactly one scan containing every viewpoint of the path (pass scan=)",
                         sorted(full.index) if len(full) else "none")
    return str(full.index[0])


def draw_on_axes(ax, viewpoints: pd.DataFrame, edges: pd.DataFrame, path: Sequence[str],
                 landmarks: pd.DataFrame | None = None, title: str | None = None,
                 rooms: pd.DataFrame | None = None, scan: str | None = None, floor_band: float = 1.5,
                 legend: bool = True, extent: str = "house", margin: float = 5.0):
    """Draw the map on an existing matplotlib Axes; returns the Axes.

    ``extent``: "house" shows the whole graph; "path" zooms to the path's bounding box
    plus ``margin`` metres (the rest of the house is still drawn, just cropped).
    """
    if extent not in ("house", "path"):
        raise ValueError(f"extent must be 'house' or 'path', got {extent!r}")
    _need(viewpoints, VIEWPOINT_COLUMNS, "viewpoints")
    _need(edges, EDGE_COLUMNS, "edges")
    path = [str(v) for v in path]
    if len(path) < 1:
        raise InputError("path", None, "path", "a non-empty list of viewpoint ids", path)
    scan = path_scan(viewpoints, path, scan)
    vp = viewpoints[viewpoints["scan"] == scan]
    if "included" in vp:
        vp = vp[vp["included"].astype(bool)]
    vp = vp.sort_values("viewpoint", kind="stable").reset_index(drop=True)
    if vp.empty:
        raise InputError("viewpoints", scan, "scan", "included viewpoints of the path's scan", "none")
    pos = pd.Series(np.arange(len(vp)), index=vp["viewpoint"].to_numpy())
    missing = [v for v in path if v not in pos.index]
    if missing:
        raise InputError("path", scan, "path", f"viewpoints of scan {scan}", missing[0])
    xy = vp[["x", "y"]].to_numpy(np.float64)
    z = vp["z"].to_numpy(np.float64) if "z" in vp else np.zeros(len(vp))
    pi = pos.loc[path].to_numpy()
    # Viewpoints near the path's floor(s) are drawn solid, others faded.
    on_floor = (z >= z[pi].min() - floor_band) & (z <= z[pi].max() + floor_band)

    if rooms is not None:
        _need(rooms, ROOM_RECT_COLUMNS, "rooms")
        rr = rooms[rooms["scan"] == scan].sort_values(["x0", "y0", "type"], kind="stable")
        colours = _room_colours(rr["type"].astype(str).unique())
        for r in rr.itertuples(index=False):  # a house has tens of rooms at most
            c = colours[str(r.type)]
            ax.add_patch(Rectangle((r.x0, r.y0), r.x1 - r.x0, r.y1 - r.y0, facecolor=(*c[:3], 0.12),
                                   edgecolor=(*c[:3], 0.6), lw=0.8, zorder=0))
            ax.text((r.x0 + r.x1) / 2, (r.y0 + r.y1) / 2, str(r.type), ha="center", va="center",
                    fontsize=6, color=(0.3, 0.3, 0.3), zorder=1)

    e = edges[edges["scan"] == scan]
    src = pos.reindex(e["src"].to_numpy()).to_numpy()
    dst = pos.reindex(e["dst"].to_numpy()).to_numpy()
    ok = ~(np.isnan(src) | np.isnan(dst))
    src, dst = src[ok].astype(np.int64), dst[ok].astype(np.int64)
    a, b = np.minimum(src, dst), np.maximum(src, dst)
    und = np.unique(np.stack([a, b], axis=1), axis=0) if len(a) else np.zeros((0, 2), np.int64)
    if len(und):
        segs = np.stack([xy[und[:, 0]], xy[und[:, 1]]], axis=1)
        solid = on_floor[und[:, 0]] & on_floor[und[:, 1]]
        ax.add_collection(LineCollection(segs[solid], colors=[(0.55, 0.55, 0.55, 0.8)], linewidths=0.5, zorder=2))
        ax.add_collection(LineCollection(segs[~solid], colors=[(0.55, 0.55, 0.55, 0.15)], linewidths=0.4,
                                         zorder=2))

    room = vp["room"] if "room" in vp else pd.Series([None] * len(vp))
    known = room.notna().to_numpy() & (room.astype(str) != "").to_numpy()
    handles = []
    if known.any():
        colours = _room_colours(room[known].astype(str).unique())
        for name in sorted(colours):
            m = known & (room.astype(str) == name).to_numpy()
            handles.append(ax.scatter(xy[m & on_floor, 0], xy[m & on_floor, 1], s=14, color=colours[name],
                                      edgecolors="none", zorder=3, label=name))
            ax.scatter(xy[m & ~on_floor, 0], xy[m & ~on_floor, 1], s=10, color=colours[name], alpha=0.15,
                       edgecolors="none", zorder=3)
    unk = ~known
    ax.scatter(xy[unk & on_floor, 0], xy[unk & on_floor, 1], s=10, color=(0.35, 0.35, 0.35), edgecolors="none",
               zorder=3, label="viewpoint" if not known.any() else "room unknown")
    ax.scatter(xy[unk & ~on_floor, 0], xy[unk & ~on_floor, 1], s=8, color=(0.35, 0.35, 0.35), alpha=0.15,
               edgecolors="none", zorder=3)

    pxy = xy[pi]
    ax.plot(pxy[:, 0], pxy[:, 1], color="#1f5fbf", lw=3.0, alpha=0.9, zorder=5, solid_capstyle="round")
    for k in range(len(pxy) - 1):  # one arrow head per hop, at its middle
        mid = (pxy[k] + pxy[k + 1]) / 2
        d = pxy[k + 1] - pxy[k]
        ax.add_patch(FancyArrowPatch(mid - 0.05 * d, mid + 0.05 * d, arrowstyle="-|>", mutation_scale=20,
                                     color="#0b3d91", lw=0, zorder=6))
    ax.scatter(pxy[:1, 0], pxy[:1, 1], s=90, marker="o", color="#2ca02c", edgecolors="black", linewidths=0.8,
               zorder=7, label="start")
    ax.scatter(pxy[-1:, 0], pxy[-1:, 1], s=110, marker="s", color="#d62728", edgecolors="black", linewidths=0.8,
               zorder=7, label="end")

    if landmarks is not None and len(landmarks):
        _need(landmarks, LANDMARK_COLUMNS, "landmarks")
        lm = landmarks.sort_values(["x", "y", "label"], kind="stable")
        ax.scatter(lm["x"], lm["y"], s=60, marker="*", color="#ff7f0e", edgecolors="black", linewidths=0.5,
                   zorder=8, label="landmark")
        for r in lm.itertuples(index=False):
            ax.annotate(str(r.label), (r.x, r.y), xytext=(4, 4), textcoords="offset points", fontsize=7,
                        zorder=9)

    if extent == "path":
        lo, hi = pxy.min(axis=0) - margin, pxy.max(axis=0) + margin
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal", adjustable="box")
    else:
        ax.set_aspect("equal", adjustable="datalim")
        ax.autoscale_view()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title if title is not None else f"{scan}: {len(path)} viewpoints", fontsize=9)
    ax.tick_params(labelsize=7)
    if legend:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=6, frameon=False, markerscale=0.8)
    return ax


def trajectory_png(viewpoints: pd.DataFrame, edges: pd.DataFrame, path: Sequence[str],
                   landmarks: pd.DataFrame | None = None, title: str | None = None,
                   rooms: pd.DataFrame | None = None, scan: str | None = None,
                   figsize=(6.0, 4.8), dpi: int = 100, **kwargs) -> bytes:
    """The map as PNG bytes (deterministic for the same inputs and matplotlib version)."""
    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    draw_on_axes(ax, viewpoints, edges, path, landmarks=landmarks, title=title, rooms=rooms, scan=scan, **kwargs)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata=PNG_METADATA)
    return buf.getvalue()


def draw_trajectory(target, viewpoints: pd.DataFrame, edges: pd.DataFrame, path: Sequence[str],
                    landmarks: pd.DataFrame | None = None, title: str | None = None,
                    rooms: pd.DataFrame | None = None, scan: str | None = None, **kwargs):
    """Top-down map of the house graph with ``path`` drawn on it.

    ``target``: a matplotlib Axes (drawn on, returned) or a PNG file path (written
    atomically, returned as a Path). ``viewpoints``: scan, viewpoint, x, y (+ z, room,
    included when present); ``edges``: scan, src, dst; ``landmarks``: x, y, label;
    ``rooms``: the embedded world's ground-truth rooms (scan, type, x0, y0, x1, y1).
    Extra keywords go to :func:`trajectory_png` / :func:`draw_on_axes` (figsize, dpi,
    floor_band, legend, extent="house"|"path", margin).
    """
    if isinstance(target, (str, Path)):
        png = trajectory_png(viewpoints, edges, path, landmarks=landmarks, title=title, rooms=rooms, scan=scan,
                             **kwargs)
        return atomic_bytes(target, png)
    return draw_on_axes(target, viewpoints, edges, path, landmarks=landmarks, title=title, rooms=rooms,
                        scan=scan, **kwargs)
