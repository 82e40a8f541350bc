"""Per-scan navigation graphs built from the canonical ``edges`` table.

Several stages (R4R, path mixing, evaluation) need shortest paths inside one house. A
Matterport3D scan has at most ~350 viewpoints, so all-pairs distances and next hops by
numpy Floyd-Warshall (O(n^3) but one vector op per pivot) are cheap and then every query is
a table lookup; they are computed lazily per scan and cached on the :class:`ScanGraph`.

Edge weight is the ``distance`` column (metres, 3-D camera distance, as the R4R script's
``weight3d``). The graph is treated as undirected: an edge present in either direction is
usable both ways, like ``networkx.from_numpy_matrix`` on the ``unobstructed`` matrix (the
Matterport3D matrices are symmetric, so this changes nothing on real data).
"""
from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np
import pandas as pd

from pipeline.errors import InputError

EDGE_COLUMNS = ("scan", "src", "dst", "distance")


def _check_columns(df: pd.DataFrame, columns: Iterable[str], what: str) -> None:
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise InputError(what, None, ", ".join(missing), f"columns {list(columns)}", list(df.columns))


class ScanGraph:
    """Undirected weighted graph of one scan, nodes indexed 0..n-1 in sorted-id order."""

    def __init__(self, scan: str, nodes: Sequence[str], src: np.ndarray, dst: np.ndarray, weight: np.ndarray):
        self.scan = scan
        self.nodes = np.asarray(sorted(set(nodes)), dtype=object)
        self.index = {v: i for i, v in enumerate(self.nodes)}
        n = len(self.nodes)
        w = np.full((n, n), np.inf)
        if len(src):
            i = np.fromiter((self.index[s] for s in src), np.int64, len(src))
            j = np.fromiter((self.index[d] for d in dst), np.int64, len(dst))
            weight = np.asarray(weight, dtype=np.float64)
            if not np.all(np.isfinite(weight) & (weight >= 0)):
                bad = int(np.argmin(np.isfinite(weight) & (weight >= 0)))
                raise InputError(f"edges[scan={scan}]", f"{src[bad]}->{dst[bad]}", "distance",
                                 "a finite distance >= 0", float(weight[bad]))
            # Both directions, keeping the shorter weight if a pair is listed twice.
            np.minimum.at(w, (i, j), weight)
            np.minimum.at(w, (j, i), weight)
        np.fill_diagonal(w, 0.0)
        self.weight = w
        self._dist: np.ndarray | None = None
        self._next: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.nodes)

    # ------------------------------------------------------------------ lookups
    def idx(self, viewpoint: str) -> int:
        try:
            return self.index[viewpoint]
        except KeyError:
            raise InputError(f"graph of scan {self.scan}", viewpoint, "viewpoint",
                             "a viewpoint with at least one edge in this scan", viewpoint) from None

    def indices(self, viewpoints: Sequence[str], record=None) -> np.ndarray:
        try:
            return np.fromiter((self.index[v] for v in viewpoints), np.int64, len(viewpoints))
        except KeyError as e:
            raise InputError(f"graph of scan {self.scan}", record, "path",
                             "viewpoints of this scan's graph", e.args[0]) from None

    def has_edge(self, a: str, b: str) -> bool:
        return a != b and bool(np.isfinite(self.weight[self.idx(a), self.idx(b)]))

    # ----------------------------------------------------------- all pairs
    def _solve(self) -> None:
        n = len(self.nodes)
        d = self.weight.copy()
        ar = np.arange(n)
        nxt = np.where(np.isfinite(d), ar[None, :], -1)
        for k in range(n):
            cand = d[:, k, None] + d[None, k, :]
            better = cand < d  # strict: on ties the earlier pivot's path is kept
            if better.any():
                d = np.where(better, cand, d)
                nxt = np.where(better, nxt[:, k, None], nxt)
        self._dist, self._next = d, nxt

    @property
    def distances(self) -> np.ndarray:
        """(n, n) shortest-path distances in metres (inf where disconnected)."""
        if self._dist is None:
            self._solve()
        return self._dist

    @property
    def next_hop(self) -> np.ndarray:
        """(n, n) first node after i on a shortest path i -> j (-1 where none)."""
        if self._next is None:
            self._solve()
        return self._next

    def shortest_distance(self, a: str, b: str) -> float:
        return float(self.distances[self.idx(a), self.idx(b)])

    def shortest_path_idx(self, i: int, j: int) -> list[int]:
        nxt = self.next_hop
        if nxt[i, j] < 0:
            return []
        out = [i]
        while i != j:
            i = int(nxt[i, j])
            out.append(i)
        return out

    def shortest_path(self, a: str, b: str) -> list[str]:
        """Viewpoint ids from ``a`` to ``b`` inclusive (``[a]`` when equal, [] if unreachable)."""
        return [self.nodes[k] for k in self.shortest_path_idx(self.idx(a), self.idx(b))]

    def path_length(self, path: Sequence[str], record=None) -> float:
        """Sum of edge lengths along ``path``; every consecutive pair must be an edge."""
        ix = self.indices(path, record)
        if len(ix) < 2:
            return 0.0
        w = self.weight[ix[:-1], ix[1:]]
        bad = ~np.isfinite(w) | (ix[:-1] == ix[1:])
        if bad.any():
            k = int(np.argmax(bad))
            raise InputError(f"graph of scan {self.scan}", record, "path",
                             "consecutive viewpoints joined by an edge", f"{path[k]} -> {path[k + 1]}")
        return float(w.sum())


class Graphs:
    """Lazily built :class:`ScanGraph` per scan from one canonical ``edges`` table."""

    def __init__(self, edges: pd.DataFrame, viewpoints: pd.DataFrame | None = None, name: str = "edges"):
        _check_columns(edges, EDGE_COLUMNS, name)
        self._edges = {s: g for s, g in edges.groupby("scan", sort=False)}
        self._extra_nodes: dict[str, np.ndarray] = {}
        if viewpoints is not None:
            # Included viewpoints without edges still exist (unreachable, not unknown).
            vp = viewpoints if "included" not in viewpoints else viewpoints[viewpoints["included"].astype(bool)]
            self._extra_nodes = {s: g["viewpoint"].to_numpy() for s, g in vp.groupby("scan", sort=False)}
        self._cache: dict[str, ScanGraph] = {}

    @classmethod
    def coerce(cls, graph) -> "Graphs":
        """Accept a Graphs or an edges DataFrame."""
        if isinstance(graph, Graphs):
            return graph
        if isinstance(graph, pd.DataFrame):
            return cls(graph)
        raise TypeError(f"expected pipeline.dataset.graph.Graphs or an edges DataFrame, got {type(graph).__name__}")

    @property
    def scans(self) -> list[str]:
        return sorted(set(self._edges) | set(self._extra_nodes))

    def __contains__(self, scan: str) -> bool:
        return scan in self._edges or scan in self._extra_nodes

    def __getitem__(self, scan: str) -> ScanGraph:
        g = self._cache.get(scan)
        if g is None:
            if scan not in self:
                raise InputError("edges", scan, "scan", "a scan present in the edges table", scan)
            e = self._edges.get(scan)
            src = e["src"].to_numpy() if e is not None else np.empty(0, object)
            dst = e["dst"].to_numpy() if e is not None else np.empty(0, object)
            w = e["distance"].to_numpy() if e is not None else np.empty(0)
            nodes = np.concatenate([src, dst, self._extra_nodes.get(scan, np.empty(0, object))])
            g = self._cache[scan] = ScanGraph(scan, nodes, src, dst, w)
        return g

    def shortest_path(self, scan: str, a: str, b: str) -> list[str]:
        return self[scan].shortest_path(a, b)

    def shortest_distance(self, scan: str, a: str, b: str) -> float:
        return self[scan].shortest_distance(a, b)

    def path_length(self, scan: str, path: Sequence[str], record=None) -> float:
        return self[scan].path_length(path, record)

    def distances(self, scan: str) -> tuple[np.ndarray, np.ndarray]:
        """(node ids, (n, n) all-pairs shortest distances) of ``scan``."""
        g = self[scan]
        return g.nodes, g.distances


def shortest_path(graphs: Graphs, scan: str, a: str, b: str) -> list[str]:
    return graphs.shortest_path(scan, a, b)


def path_length(graphs: Graphs, scan: str, path: Sequence[str]) -> float:
    return graphs.path_length(scan, path)
