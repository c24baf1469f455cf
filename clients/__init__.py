"""The vehicle client of the atdn map service: it knows only HTTP (nothing of ``models`` or ``app``).

``MapClient`` / ``AsyncMapClient`` (``clients.client``) have one method per endpoint and
``upload_sequence`` for a whole drive; values are the frozen dataclasses of ``clients.schemas``;
errors are the tree drawn in ``clients.exceptions``; ``clients.cli.client_app`` is the
``atdn client ...`` command group.
"""

from clients.client import AsyncMapClient, MapClient
from clients.exceptions import (
    APIError,
    AuthError,
    ConflictError,
    ConnectError,
    IdempotencyMismatchError,
    InFlightError,
    InputError,
    MapClientError,
    NotFoundError,
    PayloadTooLargeError,
    RateLimitError,
    ResponseFormatError,
    SequenceFormatError,
    ServerError,
    TransportError,
    ValidationError,
)
from clients.schemas import (
    Camera,
    FrameMeta,
    FrameResult,
    Health,
    IngestResult,
    Keyframe,
    KeyframePage,
    Map,
    Pose,
    RelocCandidate,
    RelocResult,
    Session,
    TrajectoryFrame,
    UploadSummary,
    pose_matrix,
)

__all__ = [
    "APIError",
    "AsyncMapClient",
    "AuthError",
    "Camera",
    "ConflictError",
    "ConnectError",
    "FrameMeta",
    "FrameResult",
    "Health",
    "IdempotencyMismatchError",
    "InFlightError",
    "IngestResult",
    "InputError",
    "Keyframe",
    "KeyframePage",
    "Map",
    "MapClient",
    "MapClientError",
    "NotFoundError",
    "PayloadTooLargeError",
    "Pose",
    "RateLimitError",
    "RelocCandidate",
    "RelocResult",
    "ResponseFormatError",
    "SequenceFormatError",
    "ServerError",
    "Session",
    "TrajectoryFrame",
    "TransportError",
    "UploadSummary",
    "ValidationError",
    "pose_matrix",
]
