"""KITTI odometry layout I/O, TUM trajectories, and the frame-pair dataset.

The layout is the real one, so a KITTI download and a synthetic drive read the same way::

    ROOT/sequences/NN/image_2/000000.png ...
    ROOT/sequences/NN/calib.txt      P0..P3 (3x4 projection matrices) and Tr
    ROOT/sequences/NN/times.txt      one timestamp in seconds per frame
    ROOT/poses/NN.txt                one 3x4 row-major T_world_camera per line (optional:
                                     KITTI's test sequences 11-21 have none)

Every parse error names the file and, where there is one, the line.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models.errors import DataFormatError, ShapeError
from models.geometry import make_pose, matrix_to_quaternion, quaternion_to_matrix, relative_pose

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of one camera at one image size, in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera resampled to ``width`` x ``height`` (pixel-centre convention)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=int(width),
            height=int(height),
        )

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def as_dict(self) -> dict[str, float | int]:
        return dataclasses.asdict(self)


# KITTI odometry sequences 00-02, left colour camera (P2), at the native 1241x376.
KITTI_00_INTRINSICS = Intrinsics(fx=718.856, fy=718.856, cx=607.1928, cy=185.2157, width=1241, height=376)
KITTI_STEREO_BASELINE_M = 0.5371
KITTI_FRAME_S = 0.1  # KITTI's cameras run at 10 Hz
# Velodyne-to-camera transform of KITTI sequences 00-02, written as the Tr line.
_KITTI_TR = (
    "4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 "
    "-7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 "
    "9.999738645903e-01 4.859485810390e-04 7.206933692422e-03 -2.921968648686e-01"
)


# --------------------------------------------------------------------------- poses


def _read_float_rows(path: Path, columns: int, what: str) -> np.ndarray:
    if not path.is_file():
        raise DataFormatError(path, f"{what} file not found")
    rows: list[list[float]] = []
    with path.open() as fh:
        for lineno, line in enumerate(fh, start=1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            parts = text.split()
            if len(parts) != columns:
                raise DataFormatError(path, f"expected {columns} numbers, found {len(parts)}", line=lineno)
            try:
                row = [float(p) for p in parts]
            except ValueError:
                raise DataFormatError(path, f"not a number in {text[:60]!r}", line=lineno) from None
            if not all(np.isfinite(row)):
                raise DataFormatError(path, "non-finite value", line=lineno)
            rows.append(row)
    if not rows:
        raise DataFormatError(path, f"{what} file is empty")
    return np.asarray(rows, dtype=np.float64)


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """A KITTI pose file -> (N, 4, 4) ``T_world_camera``."""
    rows = _read_float_rows(Path(path), 12, "pose")
    out = np.zeros((len(rows), 4, 4))
    out[:, :3, :] = rows.reshape(-1, 3, 4)
    out[:, 3, 3] = 1.0
    return out


def format_kitti_poses(poses: np.ndarray) -> str:
    """(N, 4, 4) or (N, 3, 4) -> the text of a KITTI pose file, 12 floats a line."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)):
        raise ShapeError(f"format_kitti_poses: expected (N, 4, 4) or (N, 3, 4), got {poses.shape}")
    flat = poses[:, :3, :].reshape(len(poses), 12)
    return "".join(" ".join(f"{v:.9e}" for v in row) + "\n" for row in flat)


def write_kitti_poses(path: str | Path, poses: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write_text(path, format_kitti_poses(poses))
    return path


# --------------------------------------------------------------------------- TUM


def read_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A TUM file (``timestamp tx ty tz qx qy qz qw``) -> (timestamps (N,), poses (N, 4, 4))."""
    rows = _read_float_rows(Path(path), 8, "TUM trajectory")
    try:
        R = quaternion_to_matrix(rows[:, 4:8])
    except ValueError as exc:
        raise DataFormatError(path, str(exc)) from None
    return rows[:, 0].copy(), make_pose(R, rows[:, 1:4])


def format_tum_trajectory(timestamps: Sequence[float] | np.ndarray, poses: np.ndarray) -> str:
    poses = np.asarray(poses, dtype=np.float64)
    ts = np.asarray(timestamps, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(ts) != len(poses):
        raise ShapeError(f"format_tum_trajectory: expected N timestamps and (N, 4, 4), got {ts.shape}, {poses.shape}")
    q = matrix_to_quaternion(poses[:, :3, :3])
    t = poses[:, :3, 3]
    return "".join(
        f"{stamp:.6f} " + " ".join(f"{v:.9f}" for v in (*tr, *qq)) + "\n"
        for stamp, tr, qq in zip(ts, t, q, strict=True)
    )


def write_tum_trajectory(path: str | Path, timestamps: Sequence[float] | np.ndarray, poses: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write_text(path, format_tum_trajectory(timestamps, poses))
    return path


# --------------------------------------------------------------------------- calib and times


def read_calib(path: str | Path) -> dict[str, np.ndarray]:
    """calib.txt -> {"P0": (3, 4), ..., "Tr": (3, 4)}. Lines look like ``P2: 12 floats``."""
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(path, "calibration file not found")
    out: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise DataFormatError(path, "expected 'NAME: 12 numbers'", line=lineno)
        parts = rest.split()
        if len(parts) != 12:
            raise DataFormatError(path, f"{key.strip()} has {len(parts)} numbers, expected 12", line=lineno)
        try:
            out[key.strip()] = np.asarray([float(p) for p in parts]).reshape(3, 4)
        except ValueError:
            raise DataFormatError(path, f"not a number in {key.strip()}", line=lineno) from None
    return out


def intrinsics_from_calib(path: str | Path, width: int, height: int, camera: str = "P2") -> Intrinsics:
    """Intrinsics of ``camera`` (default P2, the left colour camera) at the given image size."""
    calib = read_calib(path)
    if camera not in calib:
        raise DataFormatError(path, f"no {camera} line (found {', '.join(sorted(calib)) or 'none'})")
    P = calib[camera]
    return Intrinsics(fx=P[0, 0], fy=P[1, 1], cx=P[0, 2], cy=P[1, 2], width=width, height=height)


def write_calib(path: str | Path, intrinsics: Intrinsics, baseline_m: float = KITTI_STEREO_BASELINE_M) -> Path:
    """Write P0..P3 and Tr the way KITTI does: P1/P3 carry the stereo baseline in their 4th column."""
    K = intrinsics.K
    lines = []
    for name, offset in (("P0", 0.0), ("P1", -baseline_m), ("P2", 0.0), ("P3", -baseline_m)):
        P = np.hstack([K, np.array([[intrinsics.fx * offset], [0.0], [0.0]])])
        lines.append(f"{name}: " + " ".join(f"{v:.12e}" for v in P.ravel()))
    lines.append(f"Tr: {_KITTI_TR}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def read_times(path: str | Path) -> np.ndarray:
    return _read_float_rows(Path(path), 1, "times")[:, 0]


def write_times(path: str | Path, times: Sequence[float] | np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write_text(path, "".join(f"{t:.6e}\n" for t in np.asarray(times, dtype=np.float64)))
    return path


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


# --------------------------------------------------------------------------- sequences


@dataclass(frozen=True)
class KittiSequence:
    """One sequence of a KITTI-format root, checked on construction.

    ``poses`` is None when ROOT/poses/NN.txt does not exist (KITTI test sequences).
    """

    root: Path
    name: str
    image_paths: tuple[Path, ...]
    times: np.ndarray
    intrinsics: Intrinsics
    poses: np.ndarray | None

    @classmethod
    def open(cls, root: str | Path, sequence: str, camera: str = "image_2") -> KittiSequence:
        root = Path(root)
        seq_dir = root / "sequences" / sequence
        if not seq_dir.is_dir():
            raise DataFormatError(seq_dir, "sequence folder not found")
        image_dir = seq_dir / camera
        if not image_dir.is_dir():
            raise DataFormatError(image_dir, "image folder not found")
        images = tuple(sorted(p for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES))
        if not images:
            raise DataFormatError(image_dir, "no PNG or JPEG images")
        times = read_times(seq_dir / "times.txt")
        if len(times) != len(images):
            raise DataFormatError(seq_dir / "times.txt", f"{len(times)} timestamps for {len(images)} images")
        width, height = _image_size(images[0])
        intr = intrinsics_from_calib(seq_dir / "calib.txt", width, height)
        pose_file = root / "poses" / f"{sequence}.txt"
        poses = read_kitti_poses(pose_file) if pose_file.exists() else None
        if poses is not None and len(poses) != len(images):
            raise DataFormatError(pose_file, f"{len(poses)} poses for {len(images)} images in {image_dir}")
        return cls(root=root, name=sequence, image_paths=images, times=times, intrinsics=intr, poses=poses)

    def __len__(self) -> int:
        return len(self.image_paths)

    def require_poses(self) -> np.ndarray:
        if self.poses is None:
            raise DataFormatError(self.root / "poses" / f"{self.name}.txt", "ground-truth poses not found")
        return self.poses


def _image_size(path: Path) -> tuple[int, int]:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataFormatError(path, "not a readable image")
    return int(img.shape[1]), int(img.shape[0])


def load_image(path: str | Path, size: tuple[int, int] | None = None, grey: bool = False) -> np.ndarray:
    """Read an image as RGB (H, W, 3) or grey (H, W) uint8, resized to ``size`` = (width, height)."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR)
    if img is None:
        raise DataFormatError(path, "not a readable image")
    if not grey:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        img = cv2.resize(img, tuple(size), interpolation=cv2.INTER_AREA)
    return img


def frame_pairs(length: int, gaps: Sequence[int] = (1,), reverse: bool = False) -> list[tuple[int, int]]:
    """All (i, j) with j = i + g for g in ``gaps``; with ``reverse``, (j, i) too (backwards motion)."""
    pairs: list[tuple[int, int]] = []
    for g in gaps:
        if g < 1:
            raise ValueError(f"frame gaps must be >= 1, got {g}")
        pairs.extend((i, i + g) for i in range(length - g))
    if reverse:
        pairs.extend([(j, i) for i, j in pairs])
    return pairs


class FramePairDataset:
    """Frame pairs (i, i+g) of KITTI-format sequences with their ground-truth relative pose.

    Each item is a dict with ``image1``, ``image2`` ((3, H, W) float32 in [0, 1]), ``rel_pose``
    ((4, 4) float32, T_i_j), ``intrinsics`` ((4,) fx, fy, cx, cy at the output size),
    ``sequence``, ``i`` and ``j``. It is a torch ``Dataset`` by duck typing (``__len__`` and
    ``__getitem__``), so torch's DataLoader takes it.
    """

    def __init__(
        self,
        root: str | Path,
        sequences: Sequence[str],
        gaps: Sequence[int] = (1,),
        size: tuple[int, int] | None = None,
        reverse: bool = False,
    ) -> None:
        self.sequences = [KittiSequence.open(root, s) for s in sequences]
        for seq in self.sequences:
            seq.require_poses()
        self.size = size
        self.items: list[tuple[int, int, int]] = [
            (k, i, j) for k, seq in enumerate(self.sequences) for i, j in frame_pairs(len(seq), gaps, reverse)
        ]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict[str, object]:
        import torch

        k, i, j = self.items[index]
        seq = self.sequences[k]
        poses = seq.require_poses()
        size = self.size or (seq.intrinsics.width, seq.intrinsics.height)
        intr = seq.intrinsics.scaled(*size)
        imgs = [torch.from_numpy(load_image(seq.image_paths[n], size)).permute(2, 0, 1).float() / 255.0 for n in (i, j)]
        rel = relative_pose(poses[i], poses[j]).astype(np.float32)
        return {
            "image1": imgs[0],
            "image2": imgs[1],
            "rel_pose": torch.from_numpy(rel),
            "intrinsics": torch.tensor([intr.fx, intr.fy, intr.cx, intr.cy], dtype=torch.float32),
            "sequence": seq.name,
            "i": i,
            "j": j,
        }
