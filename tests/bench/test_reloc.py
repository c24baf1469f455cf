"""bench.reloc's recall, which bench.reloc_conditions and bench.index_places score with too."""

from __future__ import annotations

import numpy as np

from bench.reloc import recall


def test_recall_counts_queries_with_an_answer_within_the_radius_among_the_first_k() -> None:
    kf = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    queries = np.array([[1.0, 0.0, 0.0], [19.0, 0.0, 0.0], [9.0, 0.0, 4.5]])
    dist = np.linalg.norm(queries[:, None] - kf[None], axis=2)
    ranked = np.array([[0, 1], [1, 2], [2, 1]])  # the second and third queries' first answers are wrong
    assert recall(dist, ranked, 1, 5.0) == 1 / 3
    assert recall(dist, ranked, 2, 5.0) == 1.0
    assert recall(dist, ranked, 2, 0.5) == 0.0
