"""SemanticKITTI / RELLIS-3D folder layouts: lazy, memory-mapped reading and atomic writing.

Layouts (detected automatically):
  rellis: <seq>/os1_cloud_node_kitti_bin/NNNNNN.bin, <seq>/os1_cloud_node_semantickitti_label_id/NNNNNN.label
  kitti:  <seq>/velodyne/NNNNNN.bin, <seq>/labels/NNNNNN.label
both with <seq>/poses.txt (row-major 3x4 per scan), optional calib.txt (`Tr:` LiDAR -> camera),
times.txt (one stamp [s] per scan; 10 Hz assumed when absent) and the gsat velocity sidecar
velocity.txt (see `VELOCITY_HEADER`).
"""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gsat.data.frame import DataError, Frame, finite_returns

log = logging.getLogger(__name__)

LAYOUTS = {
    "rellis": ("os1_cloud_node_kitti_bin", "os1_cloud_node_semantickitti_label_id"),
    "kitti": ("velodyne", "labels"),
}
VELOCITY_FILE = "velocity.txt"
VELOCITY_HEADER = (
    "gsat velocity sidecar v1: one row per scan, body frame (x forward, y left), NaN = unknown\n"
    "cmd_vx[m/s] cmd_vy[m/s] cmd_wz[rad/s] meas_vx[m/s] meas_vy[m/s] meas_wz[rad/s]"
)
DEFAULT_PERIOD = 0.1  # [s] scan period assumed when times.txt is absent (Ouster at 10 Hz)


# ----------------------------------------------------------------------------- atomic writes

_UMASK = os.umask(0)
os.umask(_UMASK)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write bytes to `path` through a temporary file and a rename, so readers never see half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp creates 0600; give the file ordinary permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    """Write text atomically (see `atomic_write_bytes`)."""
    atomic_write_bytes(path, text.encode())


# ----------------------------------------------------------------------------- small readers


def read_scan(path: Path, mmap: bool = True) -> np.ndarray:
    """All points (N, 4) float32 [x, y, z, intensity] of a .bin file, no-returns included."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise DataError(f"{path}: cannot read scan: {exc.strerror}") from exc
    if size % 16:
        raise DataError(
            f"{path}: size {size} bytes is not a multiple of 16 (4 float32 x, y, z, intensity per point)"
        )
    if size == 0:
        return np.zeros((0, 4), dtype=np.float32)
    if mmap:
        return np.memmap(path, dtype="<f4", mode="r").reshape(-1, 4)
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)


def read_labels(path: Path, n_points: int | None = None) -> np.ndarray:
    """SemanticKITTI labels (N,) uint32 of a .label file, checked against the scan's point count."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise DataError(f"{path}: cannot read labels: {exc.strerror}") from exc
    if size % 4:
        raise DataError(f"{path}: size {size} bytes is not a multiple of 4 (one uint32 per point)")
    labels = np.fromfile(path, dtype="<u4")
    if n_points is not None and len(labels) != n_points:
        raise DataError(f"{path}: {len(labels)} labels but the scan has {n_points} points")
    return labels


def read_scan_returns(scan: Path, labels: Path | None = None) -> tuple[np.ndarray, np.ndarray | None, int]:
    """Real returns (N, 4) of a .bin scan, their semantic ids (N,) uint16 (or None) and the stored point count."""
    raw = read_scan(Path(scan))
    keep = finite_returns(raw)
    semantic = None
    if labels is not None:
        semantic = (read_labels(Path(labels), len(raw))[keep] & 0xFFFF).astype(np.uint16)
    return np.asarray(raw[keep]), semantic, len(raw)


def _read_matrix_rows(path: Path, width: int, what: str) -> np.ndarray:
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError as exc:
            raise DataError(f"{path}:{lineno}: {what} row is not numeric: {line[:60]!r}") from exc
        if len(values) != width:
            raise DataError(f"{path}:{lineno}: expected {width} numbers per {what} row, got {len(values)}")
        rows.append(values)
    return np.asarray(rows, dtype=np.float64).reshape(-1, width)


def read_poses(path: Path) -> np.ndarray:
    """Poses (K, 4, 4) float64 from a KITTI poses.txt (row-major 3x4 per line)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: poses file not found")
    rows = _read_matrix_rows(path, 12, "pose")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :4] = rows.reshape(-1, 3, 4)
    return poses


def read_calib_tr(path: Path) -> np.ndarray:
    """The 4x4 `Tr` (LiDAR -> camera) of a calib.txt; identity when the file or key is absent."""
    path = Path(path)
    if not path.is_file():
        return np.eye(4)
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        key, _, rest = line.partition(":")
        if key.strip() == "Tr":
            try:
                values = [float(v) for v in rest.split()]
            except ValueError as exc:
                raise DataError(f"{path}:{lineno}: Tr is not numeric") from exc
            if len(values) != 12:
                raise DataError(f"{path}:{lineno}: Tr needs 12 numbers, got {len(values)}")
            tr = np.eye(4)
            tr[:3, :4] = np.reshape(values, (3, 4))
            return tr
    return np.eye(4)


def read_times(path: Path) -> np.ndarray:
    """Stamps (K,) float64 [s] of a times.txt."""
    return _read_matrix_rows(Path(path), 1, "time")[:, 0]


def read_velocities(path: Path) -> np.ndarray:
    """Velocity sidecar (K, 6) float64: cmd vx, vy, wz, meas vx, vy, wz (NaN = unknown)."""
    return _read_matrix_rows(Path(path), 6, "velocity")


def velocities_from_poses(poses: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Measured body-frame velocity (K, 3) [vx, vy, wz] from poses (K, 4, 4) and stamps (K,).

    Central differences of the positions, rotated into each pose's yaw-only (levelled) frame.
    """
    k = len(poses)
    out = np.zeros((k, 3))
    if k < 2:
        return out
    pos = poses[:, :3, 3]
    yaw = np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
    vel = np.gradient(pos, times, axis=0)  # (K, 3) world frame [m/s]
    wz = np.gradient(yaw, times)
    c, s = np.cos(yaw), np.sin(yaw)
    out[:, 0] = c * vel[:, 0] + s * vel[:, 1]
    out[:, 1] = -s * vel[:, 0] + c * vel[:, 1]
    out[:, 2] = wz
    return out


# ----------------------------------------------------------------------------- sequences


def find_sequence_dir(root: Path, seq: str) -> Path:
    """The folder of sequence `seq` under a dataset root (SemanticKITTI or RELLIS-3D), or root itself."""
    root = Path(root)
    names = [seq]
    if seq.isdigit():
        names += [n for n in dict.fromkeys((seq.zfill(2), seq.zfill(5))) if n != seq]  # no name twice
    candidates = [root / "sequences" / n for n in names] + [root / n for n in names]
    for cand in candidates:
        if detect_layout(cand, missing_ok=True):
            return cand
    if seq in ("", ".") and detect_layout(root, missing_ok=True):
        return root
    raise DataError(
        f"{root}: no sequence '{seq}' (looked for {', '.join(str(c) for c in candidates)}, "
        f"each with one of {', '.join(d for d, _ in LAYOUTS.values())}/)"
    )


def list_sequences(root: Path) -> list[str]:
    """Names of the sequences found under a dataset root."""
    root = Path(root)
    base = root / "sequences" if (root / "sequences").is_dir() else root
    if not base.is_dir():
        return []
    return sorted(p.name for p in base.iterdir() if p.is_dir() and detect_layout(p, missing_ok=True))


def detect_layout(seq_dir: Path, missing_ok: bool = False) -> str | None:
    """'rellis' or 'kitti' from the scan folder's name; None (or an error) when neither exists."""
    for name, (scans, _) in LAYOUTS.items():
        if (Path(seq_dir) / scans).is_dir():
            return name
    if missing_ok:
        return None
    raise DataError(f"{seq_dir}: neither {LAYOUTS['rellis'][0]}/ nor {LAYOUTS['kitti'][0]}/ found")


@dataclass
class SequenceInfo:
    """Where a sequence's files are."""

    path: Path
    layout: str
    scans: list[Path]
    labels: list[Path | None]


class KittiSequence:
    """A lazy, indexable folder sequence: `len(seq)`, `seq[i]` -> Frame (points without no-returns)."""

    def __init__(self, root: str | Path, seq: str = "", mmap: bool = True):
        self.path = find_sequence_dir(Path(root), str(seq))
        self.name = self.path.name
        self.layout = detect_layout(self.path)
        scan_dir, label_dir = (self.path / d for d in LAYOUTS[self.layout])
        self.scan_paths = sorted(scan_dir.glob("*.bin"))
        if not self.scan_paths:
            raise DataError(f"{scan_dir}: no .bin scans")
        self.label_paths = [label_dir / (p.stem + ".label") for p in self.scan_paths]
        if not all(p.is_file() for p in self.label_paths):
            present = sum(p.is_file() for p in self.label_paths)
            if present:
                log.warning("%s: %d of %d scans have labels", label_dir, present, len(self.scan_paths))
            self.label_paths = [p if p.is_file() else None for p in self.label_paths]
        self.mmap = mmap
        n = len(self.scan_paths)
        poses_path = self.path / "poses.txt"
        poses = read_poses(poses_path)
        if len(poses) < n:
            raise DataError(f"{poses_path}: {len(poses)} poses for {n} scans in {scan_dir}")
        tr = read_calib_tr(self.path / "calib.txt")
        # Poses are of the camera in SemanticKITTI; LiDAR poses = inv(Tr) @ P @ Tr (identity for RELLIS).
        self.poses = np.linalg.inv(tr) @ poses[:n] @ tr  # (K, 4, 4) world <- LiDAR
        times_path = self.path / "times.txt"
        if times_path.is_file():
            times = read_times(times_path)
            if len(times) < n:
                raise DataError(f"{times_path}: {len(times)} stamps for {n} scans")
            self.times = times[:n]
            if np.any(np.diff(self.times) <= 0):
                raise DataError(f"{times_path}: stamps are not strictly increasing")
        else:
            self.times = np.arange(n) * DEFAULT_PERIOD
        self.cmd_vel, self.meas_vel = self._load_velocities(n)

    def _load_velocities(self, n: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        path = self.path / VELOCITY_FILE
        if not path.is_file():
            return None, None
        vel = read_velocities(path)
        if len(vel) < n:
            raise DataError(f"{path}: {len(vel)} rows for {n} scans")
        vel = vel[:n]
        cmd, meas = vel[:, :3], vel[:, 3:].copy()
        derived = velocities_from_poses(self.poses, self.times)
        missing = ~np.isfinite(meas)
        meas[missing] = derived[missing]
        cmd = None if np.isnan(cmd).all() else cmd
        return cmd, meas

    def __len__(self) -> int:
        return len(self.scan_paths)

    def raw_points(self, i: int) -> np.ndarray:
        """Scan i as stored (N, 4), organized, with no-returns."""
        return read_scan(self.scan_paths[i], mmap=self.mmap)

    def __getitem__(self, i: int) -> Frame:
        if not -len(self) <= i < len(self):
            raise IndexError(f"scan {i} out of range for {len(self)} scans in {self.path}")
        i = i % len(self)
        raw = self.raw_points(i)
        keep = finite_returns(raw)
        labels = None
        if self.label_paths[i] is not None:
            labels = read_labels(self.label_paths[i], len(raw))[keep]
        return Frame(
            points=np.ascontiguousarray(raw[keep], dtype=np.float32),
            pose=self.poses[i],
            stamp=float(self.times[i]),
            labels=labels,
            cmd_vel=None if self.cmd_vel is None else self.cmd_vel[i],
            meas_vel=None if self.meas_vel is None else self.meas_vel[i],
            index=i,
        )

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]


def open_sequence(root: str | Path, seq: str = "", mmap: bool = True) -> KittiSequence:
    """Open sequence `seq` of a folder dataset (layout detected)."""
    return KittiSequence(root, seq, mmap=mmap)


# ----------------------------------------------------------------------------- writing


def _fmt_rows(rows: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.9e}" for v in row) + "\n" for row in rows)


class SequenceWriter:
    """Writes a sequence folder frame by frame; poses, times, calib and sidecar on `close()`.

    Scans are written as given (organized, with (0, 0, 0) no-returns if the caller keeps them).
    """

    def __init__(self, seq_dir: str | Path, layout: str = "rellis"):
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {sorted(LAYOUTS)}, got {layout!r}")
        self.path = Path(seq_dir)
        self.layout = layout
        self.scan_dir, self.label_dir = (self.path / d for d in LAYOUTS[layout])
        self.scan_dir.mkdir(parents=True, exist_ok=True)
        self.poses: list[np.ndarray] = []
        self.times: list[float] = []
        self.vels: list[np.ndarray] = []
        self.has_vel = False

    def add(self, frame: Frame) -> None:
        """Append one frame (its points and labels are written now)."""
        i = len(self.poses)
        pts = np.ascontiguousarray(frame.points, dtype="<f4")
        if pts.ndim != 2 or pts.shape[1] != 4:
            raise ValueError(f"frame {i}: points must be (N, 4), got {pts.shape}")
        atomic_write_bytes(self.scan_dir / f"{i:06d}.bin", pts.tobytes())
        if frame.labels is not None:
            if len(frame.labels) != len(pts):
                raise ValueError(f"frame {i}: {len(frame.labels)} labels for {len(pts)} points")
            self.label_dir.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(self.label_dir / f"{i:06d}.label", np.asarray(frame.labels, "<u4").tobytes())
        self.poses.append(np.asarray(frame.pose, dtype=np.float64))
        self.times.append(float(frame.stamp))
        vel = np.full(6, np.nan)
        if frame.cmd_vel is not None:
            vel[:3] = frame.cmd_vel
            self.has_vel = True
        if frame.meas_vel is not None:
            vel[3:] = frame.meas_vel
            self.has_vel = True
        self.vels.append(vel)

    def close(self) -> Path:
        """Write poses.txt, times.txt, calib.txt (identity Tr) and velocity.txt; return the folder."""
        poses = np.asarray(self.poses).reshape(-1, 4, 4)
        atomic_write_text(self.path / "poses.txt", _fmt_rows(poses[:, :3, :4].reshape(-1, 12)))
        atomic_write_text(self.path / "times.txt", "".join(f"{t:.9f}\n" for t in self.times))
        atomic_write_text(self.path / "calib.txt", "Tr: " + " ".join(f"{v:g}" for v in np.eye(4)[:3].ravel()) + "\n")
        if self.has_vel:
            header = "".join(f"# {line}\n" for line in VELOCITY_HEADER.splitlines())
            atomic_write_text(self.path / VELOCITY_FILE, header + _fmt_rows(np.asarray(self.vels)))
        return self.path

    def __enter__(self) -> SequenceWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()


def write_sequence(seq_dir: str | Path, frames: Iterable[Frame], layout: str = "rellis") -> Path:
    """Write frames as one sequence folder in the given layout; returns the folder."""
    with SequenceWriter(seq_dir, layout) as writer:
        for frame in frames:
            writer.add(frame)
    return Path(seq_dir)
