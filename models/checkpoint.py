"""Reading the project's torch checkpoints: one place for the checks every loader makes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from models.errors import WeightsError


def read_checkpoint(path: str | Path, kind: str, what: str, device: str | torch.device = "cpu") -> dict[str, Any]:
    """The payload dict of a checkpoint whose ``kind`` field is ``kind``, loaded as data only.

    Raises WeightsError naming the file and ``what`` (e.g. "VO") when it is missing, is not a
    readable torch file, or is another kind of checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{path}: {what} checkpoint not found")
    try:
        # weights_only: a checkpoint is data, never code
        payload = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # torch raises several unrelated types for a bad file
        raise WeightsError(f"{path}: not a readable torch checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("kind") != kind:
        found = payload.get("kind") if isinstance(payload, dict) else type(payload).__name__
        raise WeightsError(f"{path}: not a {what} checkpoint (kind {found!r}, expected {kind!r})")
    return payload
