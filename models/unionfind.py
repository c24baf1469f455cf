"""Disjoint sets over hashable items, the smallest item of a set its root.

The shared map groups things by what joins them: sessions by inter-session edges into the map's
components, loop hypotheses by agreement into consistent groups. Roots are the smallest member,
so a component is named by its oldest session.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable
from typing import Any


class UnionFind:
    """Union-find with path halving; ``find`` of an item never seen is the item itself."""

    def __init__(self, items: Iterable[Hashable] = ()) -> None:
        self.parent: dict[Any, Any] = {i: i for i in items}

    def find(self, item: Any) -> Any:
        parent = self.parent
        parent.setdefault(item, item)
        while parent[item] != item:
            parent[item] = parent[parent[item]]
            item = parent[item]
        return item

    def union(self, a: Any, b: Any) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            lo, hi = (ra, rb) if ra < rb else (rb, ra)
            self.parent[hi] = lo

    def copy(self) -> UnionFind:
        other = UnionFind()
        other.parent = dict(self.parent)
        return other

    def groups(self) -> list[list[Any]]:
        """Every set, each sorted, in the order of their roots."""
        out: dict[Any, list[Any]] = {}
        for item in sorted(self.parent):
            out.setdefault(self.find(item), []).append(item)
        return [out[root] for root in sorted(out)]
