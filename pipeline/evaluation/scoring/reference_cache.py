"""A small thread-safe LRU of what a metric computes from a corpus's references alone.

Score passes the same references (one split) for every model and seed; BLEU and CIDEr cook
them once per distinct reference corpus instead of once per call (``bleu.py``, ``cider.py``).
"""
from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Callable


def corpus_ids(gts: dict, res: dict, metric: str) -> list:
    """The paths of a corpus in order, after checking what pycocoevalcap's scorers assume: the
    same paths on both sides, one hypothesis and at least one reference each."""
    if gts.keys() != res.keys():
        raise ValueError(f"{metric}: hypotheses and references cover different paths")
    ids = list(gts.keys())
    for i in ids:
        if not (isinstance(res[i], list) and len(res[i]) == 1 and isinstance(gts[i], list) and gts[i]):
            raise ValueError(f"{metric}: path {i!r}: expected one hypothesis and at least one reference")
    return ids


class ReferenceCache:
    def __init__(self, build: Callable[[list[list[str]]], object], size: int = 8):
        self._build = build
        self._size = size
        self._items: OrderedDict = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._items)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()

    def get(self, ref_lists: list[list[str]]):
        key = tuple(tuple(r) for r in ref_lists)
        with self._lock:
            hit = self._items.get(key)
            if hit is not None:
                self._items.move_to_end(key)
                return hit
        built = self._build(ref_lists)  # outside the lock: two threads may build one corpus twice
        with self._lock:
            self._items[key] = built
            while len(self._items) > self._size:
                self._items.popitem(last=False)
        return built
