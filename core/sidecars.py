"""Phone capture sidecars: the phone's own tracking, IMU and LiDAR depth recorded next to the video.

Importers return plain dataclasses, parsed completely before anything is returned:
  PhoneTrack  poses (OpenCV camera convention) with timestamps and optional per-frame intrinsics,
  ImuLog      accelerometer (specific force: +9.81 m/s² up at rest) and gyroscope in the IMU's axes,
  DepthFrames 16-bit millimetre depth maps with their intrinsics at the depth resolution,
  Capture     a Stray Scanner folder: footage + all of the above.
Entry points: `is_capture_folder`, `load_capture`, `load_imu_csv`, `load_pose_file`, `load_sidecar`.
Bad input raises `SidecarError` naming the file (and the line, when one row is at fault).
"""
from __future__ import annotations

import inspect
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .camera import Intrinsics, opencv_from_blender_cam
from .errors import SidecarError
from .footage import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS
from .sidecar_table import (STANDARD_GRAVITY_M_S2, Table, check_column_roles, check_timestamps, find_column,
                            find_vector, given_columns, read_table, seconds_per_time_unit, unit_hint)

#: OpenCV camera axes from other IMU axes. "ios_device": CoreMotion's portrait device axes (x right,
#: y to the top edge, z out of the screen) with the back camera's ARKit frame (x toward the Home
#: button, y up in landscape-right, z out of the screen).
CAM_FROM_IMU = {
    "opencv_camera": np.eye(3),
    "arkit_camera": np.diag([1.0, -1.0, -1.0]),
    "ios_device": np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]),
}
#: "specific_force": at rest the accelerometer reads +g up (Android, ROS). "apple": CoreMotion's raw
#: accelerometer and gravity read the direction of gravity (−1 g on z lying face up).
ACCEL_CONVENTIONS = ("specific_force", "apple")
#: What `columns` may name, per loader: vectors take their x y z (quaternion x y z w) columns in order.
IMU_COLUMN_ROLES = ("time", "accel", "gyro", "gravity")
POSE_COLUMN_ROLES = ("time", "frame", "position", "quaternion")
#: Camera conventions of pose files: ARKit/ARCore/OpenGL/Blender cameras look along −Z with y up.
POSE_CONVENTIONS = {"arkit": "opengl", "arcore": "opengl", "opengl": "opengl", "blender": "opengl",
                    "opencv": "opencv", "colmap": "opencv"}

_TIME_KEYS = {"timestamp", "timestamps", "time", "t", "ts", "stamp", "sec", "seconds", "timestampns", "timestampus",
              "timestampms", "timens", "timeus", "timems", "times", "timestampsec"}
_FRAME_KEYS = {"frame", "frameindex", "frameid", "frameno", "framenumber", "framenum"}
_POSITION_BASES = {"", "p", "pos", "position", "t", "trans", "translation", "location", "loc", "camera", "cam",
                   "cameraposition", "campos", "positionm", "posm"}
_ACCEL_BASES = {"a", "acc", "accel", "accelerometer", "acceleration", "accelerometeracceleration",
                "linearacceleration", "rawacceleration", "accelerationincludinggravity", "accelerometerraw"}
_GYRO_BASES = {"g", "w", "omega", "alpha", "gyr", "gyro", "gyroscope", "rotationrate", "gyrorotation",
               "gyrorotationrate", "gyroscoperotationrate", "angularvelocity", "rot"}
_GRAVITY_BASES = {"grav", "gravity", "motiongravity", "gravityvector"}
_QUAT_NAMES = {axis: {f"{base}{axis}" for base in ("q", "quat", "quaternion", "orientation", "rotation", "rot", "r")}
               for axis in "xyzw"}
_QUAT_NUMBERED = [("q", 0), ("q", 1), ("quat", 0), ("quaternion", 0), ("orientation", 0), ("rotation", 0)]


@dataclass
class PhoneTrack:
    """The phone's camera poses. world_from_cam is in the OpenCV camera convention; the world is the phone's
    (for ARKit: metres, +Y up against gravity). frame_numbers: the sidecar's own 0-based frame index per pose
    (Stray Scanner: video frame number − 1), or None."""

    timestamps_s: np.ndarray
    world_from_cam: np.ndarray
    intrinsics: list[Intrinsics] | None = None
    frame_numbers: np.ndarray | None = None
    source: str = ""
    world_up: np.ndarray | None = None  # the world's up axis when the app aligns it with gravity

    def __len__(self) -> int:
        return len(self.timestamps_s)


@dataclass
class ImuLog:
    """accel_m_s2: specific force (reads +9.81 up at rest); gyro_rad_s: right-handed rates; gravity: (N, 3)
    pointing down in m/s², or None; all in the IMU's axes, which `cam_from_imu` turns into OpenCV camera axes."""

    timestamps_s: np.ndarray
    accel_m_s2: np.ndarray
    gyro_rad_s: np.ndarray
    gravity: np.ndarray | None = None
    cam_from_imu: np.ndarray = field(default_factory=lambda: np.eye(3))
    source: str = ""

    def __len__(self) -> int:
        return len(self.timestamps_s)


@dataclass
class DepthFrames:
    """Depth maps on disk: `depth_scale_m` metres per stored unit (0 = no measurement), intrinsics at the depth
    resolution, confidence maps (0 low … 2 high) or None. frame_numbers: the sidecar's 0-based frame index."""

    paths: list[str]
    timestamps_s: np.ndarray
    intrinsics: Intrinsics
    confidence_paths: list[str] | None = None
    frame_numbers: np.ndarray | None = None
    depth_scale_m: float = 0.001

    def __len__(self) -> int:
        return len(self.paths)

    def depth_m(self, i: int) -> np.ndarray:
        """Depth map `i` in metres along the camera axis, NaN where there is no measurement."""
        import cv2

        raw = cv2.imread(self.paths[i], cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise SidecarError(f"{self.paths[i]}: cannot read the depth map")
        depth = raw.astype(np.float32) * np.float32(self.depth_scale_m)
        depth[raw == 0] = np.nan
        return depth

    def confidence(self, i: int) -> np.ndarray | None:
        import cv2

        if self.confidence_paths is None:
            return None
        conf = cv2.imread(self.confidence_paths[i], cv2.IMREAD_UNCHANGED)
        if conf is None:
            raise SidecarError(f"{self.confidence_paths[i]}: cannot read the confidence map")
        return conf


@dataclass
class Capture:
    """A phone capture folder: the footage and everything the app recorded beside it."""

    folder: str
    footage_path: str
    track: PhoneTrack
    imu: ImuLog | None
    depth: DepthFrames | None
    intrinsics: Intrinsics  # of the footage (full resolution), from camera_matrix.csv or the first pose row
    warnings: list[str] = field(default_factory=list)


# ----------------------------------------------------------------------------------------------- IMU


def load_imu_csv(path, time_unit: str | None = None, accel_unit: str | None = None, gyro_unit: str | None = None,
                 accel_convention: str = "specific_force", imu_frame: str = "opencv_camera",
                 columns: dict | None = None) -> ImuLog:
    """A generic IMU CSV: a timestamp, accelerometer x/y/z, gyroscope x/y/z and optionally gravity x/y/z.

    Columns are found by name in their common spellings (accel_x, ax, accelerometerAccelerationX(G), gyro_x,
    wx, rotationRateX, gravity_x, ...), or given: `columns` maps the roles time, accel, gyro, gravity to header
    names (three each for the vectors, x y z). Units are read from the header (`(g)`, `(deg/s)`, `timestamp_ns`),
    given (time_unit 's'|'ms'|'us'|'ns', accel_unit 'g'|'m/s2', gyro_unit 'rad/s'|'deg/s') or detected from
    magnitudes: accelerations near 1 are in g, timestamps by their median step, rates above 40 in deg/s.
    """
    if accel_convention not in ACCEL_CONVENTIONS:
        raise SidecarError(f"unknown accelerometer convention {accel_convention!r} (use {ACCEL_CONVENTIONS})")
    if imu_frame not in CAM_FROM_IMU:
        raise SidecarError(f"unknown IMU frame {imu_frame!r} (use one of {', '.join(CAM_FROM_IMU)})")
    check_column_roles(path, columns, IMU_COLUMN_ROLES)
    table = read_table(path)
    t_col = _time_column(table, columns)
    a_cols = given_columns(table, columns, "accel", 3) or _accel_columns(table)
    w_cols = given_columns(table, columns, "gyro", 3) or find_vector(
        table, _GYRO_BASES, "gyroscope", contains=("gyro", "rotationrate", "angular"))
    g_cols = given_columns(table, columns, "gravity", 3) or find_vector(
        table, _GRAVITY_BASES, "gravity", required=False, contains=("grav",))

    raw_t = table.floats(t_col, "timestamp")
    check_timestamps(raw_t, table, t_col)
    timestamps = raw_t * seconds_per_time_unit(raw_t, table.path, time_unit or unit_hint(table, t_col) or None)
    accel = np.stack([table.floats(i, "acceleration") for i in a_cols], axis=1)
    gyro = np.stack([table.floats(i, "rotation rate") for i in w_cols], axis=1)
    gravity = None if g_cols is None else np.stack([table.floats(i, "gravity") for i in g_cols], axis=1)

    to_m_s2 = _accel_factor(accel, table.path, accel_unit or unit_hint(table, a_cols[0]))
    accel = accel * to_m_s2
    if gravity is not None:
        gravity = gravity * _accel_factor(gravity, table.path, accel_unit or unit_hint(table, g_cols[0]))
    gyro = gyro * _gyro_factor(gyro, table.path, gyro_unit or unit_hint(table, w_cols[0]))
    sign = -1.0 if accel_convention == "apple" else 1.0
    accel = sign * accel
    if gravity is not None:
        gravity = -sign * gravity  # stored pointing down
    return ImuLog(timestamps, accel, gyro, gravity, CAM_FROM_IMU[imu_frame].copy(),
                  f"{table.path} (IMU CSV, {imu_frame} axes, {accel_convention})")


def _accel_columns(table: Table, required: bool = True) -> list[int] | None:
    return find_vector(table, _ACCEL_BASES, "accelerometer", required, contains=("acc",), excludes=("user", "grav"))


def _time_column(table: Table, columns: dict | None) -> int:
    return _named_or_found(table, columns, "time", _TIME_KEYS, "timestamp", contains=("time", "stamp"))


def _named_or_found(table: Table, columns: dict | None, role: str, keys: set[str], what: str, **find) -> int | None:
    """The column the user named for `role`, else the one `find_column` finds by its common spellings."""
    given = given_columns(table, columns, role, 1)
    return given[0] if given else find_column(table, keys, what, **find)


def _accel_factor(values: np.ndarray, path: str, unit: str) -> float:
    unit = unit.replace("²", "2").replace("^", "").replace("/", "").replace("*", "").lower()
    if unit in ("g", "gs", "gravity"):
        return STANDARD_GRAVITY_M_S2
    if unit in ("ms2", "mss", "mps2", "m", "ms-2"):
        return 1.0
    if unit:
        raise SidecarError(f"{path}: unknown acceleration unit {unit!r} (use 'g' or 'm/s2')")
    median = float(np.median(np.linalg.norm(values, axis=1)))
    return STANDARD_GRAVITY_M_S2 if median < 3.0 else 1.0


def _gyro_factor(values: np.ndarray, path: str, unit: str) -> float:
    unit = unit.replace("°", "deg").replace("/", "").lower()
    if unit.startswith("deg") or unit == "dps":
        return np.pi / 180.0
    if unit in ("rads", "rad", "radsec", "rps"):
        return 1.0
    if unit:
        raise SidecarError(f"{path}: unknown rotation-rate unit {unit!r} (use 'rad/s' or 'deg/s')")
    return np.pi / 180.0 if float(np.percentile(np.abs(values), 99)) > 40.0 else 1.0


# ----------------------------------------------------------------------------------------------- poses


def load_pose_file(path, convention: str | None = None, quat_order: str | None = None,
                   time_unit: str | None = None, columns: dict | None = None) -> PhoneTrack:
    """A generic pose CSV or JSON: a timestamp, a camera position and an orientation quaternion per row.

    convention: "arkit"/"opengl"/"arcore"/"blender" (camera looks along −Z, y up) or "opencv"/"colmap"; a JSON
    file may name it itself ({"convention": ..., "poses": [...]}). The quaternion order is read from the
    column names (qx, qy, qz, qw in any order) or given as quat_order "xyzw" | "wxyz". JSON records are
    flattened: {"position": [x, y, z]} gives position_x..z, {"orientation": {"x":..}} orientation_x...,
    a 4×4 "transform" (or "world_from_cam") replaces position + quaternion. `columns` maps the roles time,
    frame, position (x y z) and quaternion (x y z w) to header names where the file's own are not recognised.
    """
    check_column_roles(path, columns, POSE_COLUMN_ROLES)
    path = Path(path)
    if path.suffix.lower() == ".json":
        table, file_convention = _json_table(path)
        convention = convention or file_convention
    else:
        table = read_table(path)
    if convention is None:
        raise SidecarError(f"{path}: name the camera convention of the poses (arkit/opengl or opencv)")
    return _track_from_table(table, convention, quat_order, time_unit, f"{path} (pose file, {convention})",
                             columns=columns)


def _track_from_table(table: Table, convention: str, quat_order: str | None, time_unit: str | None,
                      source: str, intrinsics_size: tuple[int, int] | None = None,
                      columns: dict | None = None) -> PhoneTrack:
    key = POSE_CONVENTIONS.get(convention.lower())
    if key is None:
        raise SidecarError(f"{table.path}: unknown camera convention {convention!r} "
                           f"(use one of {', '.join(POSE_CONVENTIONS)})")
    t_col = _time_column(table, columns)
    raw_t = table.floats(t_col, "timestamp")
    check_timestamps(raw_t, table, t_col)
    timestamps = raw_t * seconds_per_time_unit(raw_t, table.path, time_unit or unit_hint(table, t_col) or None)
    f_col = _named_or_found(table, columns, "frame", _FRAME_KEYS, "frame", required=False)
    frames = None if f_col is None else _frame_numbers(table, f_col)

    pos_cols = given_columns(table, columns, "position", 3)
    q_cols = given_columns(table, columns, "quaternion", 4)
    poses = None if pos_cols or q_cols else _matrix_columns(table)
    if poses is None:
        pos_cols = pos_cols or find_vector(table, _POSITION_BASES, "position")
        position = np.stack([table.floats(i, "position") for i in pos_cols], axis=1)
        rotation = _quaternions(table, quat_order, q_cols)
        poses = np.tile(np.eye(4), (len(timestamps), 1, 1))
        poses[:, :3, :3] = rotation
        poses[:, :3, 3] = position
    if key == "opengl":
        poses = opencv_from_blender_cam(poses)

    intrinsics = None
    names = [k for k, _ in table.column_keys()]
    if intrinsics_size is not None and all(k in names for k in ("fx", "fy", "cx", "cy")):
        fx, fy, cx, cy = (table.floats(names.index(k), k) for k in ("fx", "fy", "cx", "cy"))
        w, h = intrinsics_size
        intrinsics = [Intrinsics(*vals, w, h) for vals in zip(fx, fy, cx, cy)]
    up = np.array([0.0, 1.0, 0.0]) if convention.lower() in ("arkit", "arcore") else None
    return PhoneTrack(timestamps, poses, intrinsics, frames, source, up)


def _frame_numbers(table: Table, col: int) -> np.ndarray:
    values = table.floats(col, "frame number")
    bad = np.flatnonzero(values != np.round(values))
    if len(bad):
        raise SidecarError(f"{table.path}, {table.row_word} {table.lines[bad[0]]}: frame number "
                           f"({table.header[col]!r}) is {values[bad[0]]:g}, not a whole number")
    return values.astype(np.int64)


def _quaternions(table: Table, quat_order: str | None, given: list[int] | None = None) -> np.ndarray:
    """(N, 3, 3) rotations from quaternion columns: `given` (x y z w), named (qx..qw) or numbered (q0..q3)
    with `quat_order`."""
    names = [k for k, _ in table.column_keys()]
    named = {axis: next((i for i, k in enumerate(names) if k in _QUAT_NAMES[axis]), None) for axis in "xyzw"}
    if given:
        cols = given
    elif all(v is not None for v in named.values()):
        cols = [named[a] for a in "xyzw"]
    else:
        cols = None
        for base, start in _QUAT_NUMBERED:
            idx = [names.index(f"{base}{start + j}") if f"{base}{start + j}" in names else None for j in range(4)]
            if all(i is not None for i in idx):
                if quat_order not in ("xyzw", "wxyz"):
                    raise SidecarError(f"{table.path}: quaternion columns {', '.join(table.header[i] for i in idx)} "
                                       f"do not say their order: give them as the quaternion columns in x, y, z, w order "
                                       "(or quat_order 'xyzw' or 'wxyz')")
                cols = idx if quat_order == "xyzw" else idx[1:] + idx[:1]
                break
        if cols is None:
            raise SidecarError(f"{table.path}: no quaternion columns (qx, qy, qz, qw) and no 4x4 matrix columns "
                               f"(the header has {', '.join(table.header)})")
    quat = np.stack([table.floats(i, "quaternion") for i in cols], axis=1)
    norms = np.linalg.norm(quat, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > 0.1)
    if len(bad):
        raise SidecarError(f"{table.path}, {table.row_word} {table.lines[bad[0]]}: the quaternion has length "
                           f"{norms[bad[0]]:.3g}, not 1 (wrong columns or order?)")
    return Rotation.from_quat(quat / norms[:, None]).as_matrix()


def _matrix_columns(table: Table) -> np.ndarray | None:
    """(N, 4, 4) poses from 16 columns <base>00 … <base>33 (row-major), or None."""
    names = [k for k, _ in table.column_keys()]
    for base in ("transform", "worldfromcam", "matrix", "pose", "m", "t"):
        keys = [f"{base}{i}{j}" for i in range(4) for j in range(4)]
        if all(k in names for k in keys):
            vals = np.stack([table.floats(names.index(k), "matrix entry") for k in keys], axis=1).reshape(-1, 4, 4)
            rot = vals[:, :3, :3]
            err = np.abs(rot @ np.transpose(rot, (0, 2, 1)) - np.eye(3)).max(axis=(1, 2))
            bad = np.flatnonzero((err > 1e-3) | (np.abs(vals[:, 3] - [0, 0, 0, 1]).max(axis=1) > 1e-6))
            if len(bad):
                raise SidecarError(f"{table.path}, {table.row_word} {table.lines[bad[0]]}: the 4x4 pose is not "
                                   f"a rigid transform (row-major world_from_cam expected)")
            return vals
    return None


def _json_table(path: Path) -> tuple[Table, str | None]:
    """A Table from a JSON list of pose records (or {"poses"/"frames": [...]}) and the convention it names."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SidecarError(f"{path}: file not found") from None
    except (OSError, ValueError) as exc:
        raise SidecarError(f"{path}: not valid JSON ({exc})") from None
    convention = None
    if isinstance(data, dict):
        convention = data.get("convention")
        data = next((data[k] for k in ("poses", "frames", "trajectory") if isinstance(data.get(k), list)), None)
    if not isinstance(data, list) or not data or not all(isinstance(r, dict) for r in data):
        raise SidecarError(f"{path}: expected a list of pose records (or {{'poses': [...]}})")
    flat = [_flatten(r) for r in data]
    header = list(flat[0])
    for k, record in enumerate(flat):
        missing = [h for h in header if h not in record]
        if missing:
            raise SidecarError(f"{path}, record {k + 1}: missing {', '.join(missing)}")
    rows = [[str(r[h]) for h in header] for r in flat]
    return Table(str(path), header, rows, list(range(1, len(rows) + 1)), "record"), convention


def _flatten(value, prefix: str = "") -> dict:
    """{"position": [1, 2, 3]} → {"position_x": 1, ...}; 4×4 nested lists → name_i_j; 4-lists → name_0..3."""
    out: dict = {}
    if isinstance(value, dict):
        for k, v in value.items():
            out.update(_flatten(v, f"{prefix}_{k}" if prefix else str(k)))
    elif isinstance(value, list):
        if len(value) == 4 and all(isinstance(r, list) and len(r) == 4 for r in value):
            for i, r in enumerate(value):
                for j, v in enumerate(r):
                    out[f"{prefix}_{i}_{j}"] = v
        elif len(value) == 16 and not any(isinstance(v, list) for v in value):
            for n, v in enumerate(value):
                out[f"{prefix}_{n // 4}_{n % 4}"] = v
        elif len(value) == 3:
            for axis, v in zip("xyz", value):
                out[f"{prefix}_{axis}"] = v
        else:
            for n, v in enumerate(value):
                out[f"{prefix}_{n}"] = v
    else:
        out[prefix] = "nan" if value is None else value
    return out


# ----------------------------------------------------------------------------------------------- Stray Scanner


def is_capture_folder(path) -> bool:
    """A Stray Scanner style capture: a folder holding rgb.mp4 and odometry.csv."""
    p = Path(path)
    return p.is_dir() and (p / "odometry.csv").is_file() and (p / "rgb.mp4").is_file()


def capture_folder_of(path) -> Path | None:
    """The capture folder `path` is or lies in, or None: a file picked in one (its rgb.mp4, odometry.csv,
    imu.csv, a depth map) means the capture, whose logs only its loader reads in the app's conventions.
    Another video or image kept there is footage of its own."""
    p = Path(path)
    if is_capture_folder(p):
        return p
    if p.parent.name in ("depth", "confidence") and is_capture_folder(p.parent.parent):
        return p.parent.parent  # one of its depth or confidence maps: never footage of its own
    own = p.name == "rgb.mp4" or p.suffix.lower() not in VIDEO_EXTENSIONS + IMAGE_EXTENSIONS
    return p.parent if own and is_capture_folder(p.parent) else None


def load_capture(folder) -> "Capture":
    """Everything in a Stray Scanner folder: rgb.mp4, odometry.csv (ARKit poses), camera_matrix.csv, and when
    present imu.csv (CoreMotion raw: device axes, gravity-direction sign) and depth/ + confidence/ PNGs."""
    from .footage import open_footage

    folder = Path(folder)
    if not is_capture_folder(folder):
        raise SidecarError(f"{folder}: not a capture folder (rgb.mp4 and odometry.csv are required)")
    info = open_footage(folder / "rgb.mp4")
    if info.rotation_deg:
        raise SidecarError(f"{folder / 'rgb.mp4'}: the video carries a {info.rotation_deg} deg rotation; the capture's "
                           "poses and camera matrix are in the camera sensor's frame, and rotated captures are not "
                           "supported (re-export the video unrotated)")
    size = (info.width, info.height)
    track = _track_from_table(read_table(folder / "odometry.csv"), "arkit", None, "s",
                              f"{folder / 'odometry.csv'} (Stray Scanner, ARKit)", size)
    if track.frame_numbers is None:
        raise SidecarError(f"{folder / 'odometry.csv'}: no 'frame' column")
    warnings: list[str] = []
    k_path = folder / "camera_matrix.csv"
    if k_path.is_file():
        intrinsics = _camera_matrix(k_path, size)
    elif track.intrinsics:
        intrinsics = track.intrinsics[0]
        warnings.append("no camera_matrix.csv: intrinsics from the first odometry row")
    else:
        raise SidecarError(f"{k_path}: file not found, and odometry.csv has no fx/fy/cx/cy columns")
    imu = None
    if (folder / "imu.csv").is_file():
        imu = load_imu_csv(folder / "imu.csv", time_unit="s", accel_convention="apple", imu_frame="ios_device")
    depth = _depth_frames(folder, track, intrinsics) if (folder / "depth").is_dir() else None
    return Capture(str(folder), str(folder / "rgb.mp4"), track, imu, depth, intrinsics, warnings)


def _camera_matrix(path: Path, size: tuple[int, int]) -> Intrinsics:
    try:
        k = np.loadtxt(path, delimiter=",", ndmin=2)
    except ValueError as exc:
        raise SidecarError(f"{path}: not a 3x3 comma-separated matrix ({exc})") from None
    if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise SidecarError(f"{path}: expected a 3x3 camera matrix with positive focal lengths, got shape {k.shape}")
    return Intrinsics(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), size[0], size[1])


def _depth_frames(folder: Path, track: PhoneTrack, rgb: Intrinsics) -> DepthFrames:
    """Depth PNGs (one per odometry frame, named by frame number), checked for size and bit depth."""

    paths = sorted((folder / "depth").glob("*.png"))
    if not paths:
        raise SidecarError(f"{folder / 'depth'}: the folder holds no PNG depth maps")
    frame_of_row = {int(f): i for i, f in enumerate(track.frame_numbers)}
    numbers, times, conf_paths = [], [], []
    size0 = None
    has_conf = (folder / "confidence").is_dir()
    for p in paths:
        if not p.stem.isdigit():
            raise SidecarError(f"{p}: depth maps must be named by frame number (000012.png)")
        number = int(p.stem)
        if number not in frame_of_row:
            raise SidecarError(f"{p}: frame {number} has no pose in odometry.csv")
        size, mode = _png_size(p)
        if mode not in ("I;16", "I;16B", "I;16L", "I"):
            raise SidecarError(f"{p}: depth maps must be 16-bit millimetres, this one is {mode}")
        size0 = size0 or size
        if size != size0:
            raise SidecarError(f"{p}: {size[0]}x{size[1]} depth map, the others are {size0[0]}x{size0[1]}")
        if has_conf:
            c = folder / "confidence" / p.name
            if not c.is_file():
                raise SidecarError(f"{c}: confidence map missing for depth map {p.name}")
            if _png_size(c)[0] != size0:
                raise SidecarError(f"{c}: confidence map size {_png_size(c)[0]} differs from its depth map {size0}")
            conf_paths.append(str(c))
        numbers.append(number)
        times.append(track.timestamps_s[frame_of_row[number]])
    sx, sy = size0[0] / rgb.width, size0[1] / rgb.height
    intr = Intrinsics(rgb.fx * sx, rgb.fy * sy, (rgb.cx + 0.5) * sx - 0.5, (rgb.cy + 0.5) * sy - 0.5,
                      size0[0], size0[1])
    return DepthFrames([str(p) for p in paths], np.array(times), intr, conf_paths if has_conf else None,
                       np.array(numbers, dtype=np.int64))


def _png_size(path: Path) -> tuple[tuple[int, int], str]:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            return img.size, img.mode
    except (OSError, UnidentifiedImageError) as exc:
        raise SidecarError(f"{path}: not a readable PNG ({exc})") from None


# ----------------------------------------------------------------------------------------------- any


SIDECAR_KINDS = ("capture", "imu", "poses")


def load_sidecar(path, kind: str | None = None, **options):
    """Load whatever `path` is: a capture folder → Capture, an IMU CSV → ImuLog, a pose CSV/JSON → PhoneTrack.

    kind ("capture", "imu", "poses") skips detection, else: a folder is a capture, then the column roles given
    decide, then the file's header. `options` go to the loader (units, conventions); one that the detected
    kind's loader does not take is an error, not silently dropped.
    """
    p = Path(path)
    roles = set(options.get("columns") or {})
    if kind is None:
        if p.is_dir():
            kind = "capture"
        elif roles - {"time"}:  # a role only one kind has
            kind = "poses" if roles & (set(POSE_COLUMN_ROLES) - {"time"}) else "imu"
        elif p.suffix.lower() == ".json":
            kind = "poses"
        else:
            table = read_table(p)
            posed = _quaternion_like(table) or _matrix_columns(table) is not None
            # a pose convention given says poses, unless the header is an IMU log's
            kind = "poses" if posed or ("convention" in options and _accel_columns(table, False) is None) else "imu"
    return check_loader_options(p, kind, options)(p, **options)


def check_loader_options(path, kind: str, options: dict):
    """The loader of `kind`, once it is clear it takes every one of `options`."""
    loader = {"capture": load_capture, "imu": load_imu_csv, "poses": load_pose_file}.get(kind)
    if loader is None:
        raise SidecarError(f"{path}: unknown sidecar kind {kind!r} (use one of {', '.join(SIDECAR_KINDS)})")
    unused = sorted(set(options) - set(inspect.signature(loader).parameters))
    if unused:
        raise SidecarError(f"{path} is {_KIND_NAMES[kind]}: its {' or '.join(u.replace('_', ' ') for u in unused)} "
                           "cannot be given")
    return loader


_KIND_NAMES = {"capture": "a capture folder", "imu": "an IMU log", "poses": "a pose file"}


def _quaternion_like(table: Table) -> bool:
    names = {k for k, _ in table.column_keys()}
    named = all(names & _QUAT_NAMES[a] for a in "xyzw")
    numbered = any(all(f"{b}{s + j}" in names for j in range(4)) for b, s in _QUAT_NUMBERED)
    return named or numbered
