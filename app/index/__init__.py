"""Per-map FAISS indexes of keyframe embeddings, kept in step with the keyframes table.

This package is the only place in the project that imports faiss. ``MapIndex`` wraps one
map's index (and its file format); ``IndexManager`` loads, catches up, rebuilds, saves and
drops them for a multi-threaded service, with the database as the source of truth.
"""

from app.index.manager import IndexManager, LoadReport
from app.index.map_index import IndexFileError, IndexParams, MapIndex

__all__ = ["IndexFileError", "IndexManager", "IndexParams", "LoadReport", "MapIndex"]
