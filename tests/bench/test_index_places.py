"""bench.index_places' scoring: a query is placed when one of its first k answers is near it."""

from __future__ import annotations

import numpy as np

from bench.index_places import place_recall


def test_place_recall_counts_answers_within_the_radius_among_the_first_k() -> None:
    kf = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    queries = np.array([[1.0, 0.0, 0.0], [19.0, 0.0, 0.0], [9.0, 0.0, 4.5]])
    ranked = np.array([[0, 1], [1, 2], [-1, 1]])  # the last query's first answer is missing
    assert place_recall(queries, kf, ranked, 1, 5.0) == 1 / 3
    assert place_recall(queries, kf, ranked, 2, 5.0) == 1.0
    assert place_recall(queries, kf, ranked, 2, 0.5) == 0.0
    # a missing answer (-1) is never near, even where row 0 would be
    assert place_recall(np.zeros((1, 3)), kf, np.array([[-1, -1]]), 2, 5.0) == 0.0
