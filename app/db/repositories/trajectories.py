"""Trajectories: a session's frames in index order."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.models import (
    Frame,
)
from app.db.repositories._common import column, pose_column
from app.db.repositories.sessions import get_session
from app.db.types import (
    PoseArray,
)


@dataclass(frozen=True)
class Trajectory:
    """The frames of a session in index order.

    Shape: ``index`` (N,) int64, ``timestamp`` (N,) float64, ``pose`` (N, 3, 4) float64 in the
    session frame, ``keyframe_id`` (N,) int64 with -1 where the frame is not a keyframe;
    ``T_map_session`` (3, 4) maps these poses into the map frame.
    """

    session_id: int
    T_map_session: PoseArray
    index: npt.NDArray[np.int64]
    timestamp: npt.NDArray[np.float64]
    pose: npt.NDArray[np.float64]
    keyframe_id: npt.NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.index.shape[0])


def session_trajectory(session: Session, *, session_id: int) -> Trajectory:
    """The whole trajectory of a session. Raises NotFound."""
    drive = get_session(session, session_id=session_id)
    rows = session.execute(
        select(Frame.index, Frame.timestamp, Frame.pose, Frame.keyframe_id)
        .where(Frame.session_id == session_id)
        .order_by(Frame.index)
    ).all()
    return Trajectory(
        session_id=session_id,
        T_map_session=drive.T_map_session,
        index=column(rows, 0),
        timestamp=column(rows, 1, np.float64),
        pose=pose_column(rows, 2),
        keyframe_id=column(rows, 3, none=-1),
    )
