"""CoVLA: 20 fps front-camera scenes with per-frame vehicle states and captions.

Layout read (the CoVLA release)::

    videos/SCENE.mp4        front camera, 20 fps (1928x1208 H.265 in the release)
    states/SCENE.jsonl      one record per video frame: ego_state (vEgo, aEgo, steeringAngleDeg,
                            blinkers, the localizer's calibrated-frame velocities / accelerations /
                            angular velocities, orientations_ned, positions_ecef, timestamp in ms ...),
                            trajectory (60x3, ego frame), intrinsic_matrix, extrinsic_matrix, frame_id
    captions/SCENE.jsonl    one record per video frame: plain_caption, rich_caption, risk, weather, road ...

A record is either a bare dict (the Mini release: ego state nested under `ego_state`, frame id in
`frame_id` or implied by the record's position) or `{"FRAME_ID": {...}}` (the full release: ego state
fields flat beside the trajectory). Both shapes are accepted in any mix, and records may be separated
by newlines or simply concatenated.

Poses. CoVLA ships no map-frame pose, so the ego path is reconstructed in a local frame whose origin
is the scene's first pose (`pose=odometry`, the default): x east, y north when the states carry a
NED heading, otherwise x along the first heading. The heading comes, in order of preference
(`yaw=auto`), from `orientations_ned` (absolute, no drift), from integrating the calibrated yaw rate,
or from the steering angle through a kinematic bicycle (`wheelbase`, `steer_ratio` options; that
path assumes no lateral slip at the reference point). Position integrates the ego-frame velocity
(`velocities_calib`, or vEgo straight ahead) rotated into the local frame with the
endpoint-corrected trapezoid rule, dp = h/2 (g0 + g1) + h^2/12 (g0' - g1'), which is fourth-order
accurate; g' uses the calibrated accelerations where present, causal derivatives otherwise (the
step to frame k + 1 reads nothing after it). A pose therefore uses only the states up to its own
frame, and so does every dynamics field: the recorded vEgo / aEgo / calibrated values, or (yaw
rate from headings alone) the causal derivative of the heading, null for the first frame.
`pose=ecef` instead places `positions_ecef` on the tangent plane of the first position (east, north,
up), with headings from `orientations_ned`.

Other fields: caption = the frame's plain_caption (None without a captions file); driving command from
the blinkers (`command=blinkers`: left only 0, right only 2, neither 1 = follow the road, both 3) or
None (`command=none`); agents None (CoVLA has no boxes); split train unless `val_fraction` /
`test_fraction` assign scenes by a hash of their id. Options arrive as strings from the command line.

Bad input: a malformed record names the file and line; states that do not cover the video frame for
frame, repeated frame ids or timestamps that do not increase name the states file. A scene whose video
is missing or empty (0 bytes, e.g. an interrupted download) is skipped and reported (SkipLog).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import av
import numpy as np

from dawn_data.errors import DawnDataError, SkipLog
from dawn_data.geometry import ecef_from_ned, ecef_to_geodetic, rotate_from_ego
from dawn_data.kinematics import causal_rate
from dawn_data.records import Camera, FrameRecord, LogRecord
from dawn_data.sources.base import Source
from dawn_data.video import threaded_decoding

CAMERA = "CAM_FRONT"
TIMESTAMP_SCALE_US = {"s": 1_000_000, "ms": 1_000, "us": 1, "ns": 0.001}
_DATE = re.compile(r"^(\d{4}-\d{2}-\d{2})--")
_FRAME_KEY = re.compile(r"[0-9]+")
_FLOAT_MAX = float(np.finfo(np.float64).max)


# ---------------------------------------------------------------------------------------------
# Records: JSON objects one after another, each a state or caption of one frame


def iter_json_records(text: str, path: Path | str) -> Iterator[tuple[int, object]]:
    """(line number, JSON value) of every value in `text`, newline-separated or concatenated."""
    decoder = json.JSONDecoder()
    pos, n, line = 0, len(text), 1
    while True:
        start = pos
        while pos < n and text[pos] in " \t\r\n":
            pos += 1
        line += text.count("\n", start, pos)
        if pos >= n:
            return
        try:
            value, end = decoder.raw_decode(text, pos)
        except json.JSONDecodeError as e:
            # the record that starts on this line is broken, wherever the decoder noticed it
            where = f"column {e.colno}" if e.lineno == line else f"line {e.lineno} column {e.colno}"
            raise DawnDataError(path, f"line {line}: not valid JSON ({e.msg} at {where})") from None
        except ValueError as e:  # e.g. an integer literal beyond Python's digit limit
            raise DawnDataError(path, f"line {line}: not valid JSON ({e})") from None
        except RecursionError:
            raise DawnDataError(path, f"line {line}: JSON nested too deeply") from None
        yield line, value
        line += text.count("\n", pos, end)
        pos = end


def split_frame_record(value: object, path: Path | str, line: int) -> tuple[int | None, dict]:
    """(frame id or None, record body) of one record in either shape."""
    if not isinstance(value, dict):
        raise DawnDataError(path, f"line {line}: a record must be a JSON object, got {type(value).__name__}")
    if len(value) == 1:
        ((key, body),) = value.items()
        if _FRAME_KEY.fullmatch(key) and isinstance(body, dict):
            inner = body.get("frame_id")
            if inner is not None and _integer(inner, "frame_id", path, line) != int(key):
                raise DawnDataError(path, f"line {line}: record key {key} disagrees with frame_id {inner}")
            return int(key), body
    fid = value.get("frame_id")
    return (None if fid is None else _integer(fid, "frame_id", path, line)), value


def _integer(v: object, name: str, path: Path | str, line: int) -> int:
    ok = isinstance(v, int) and not isinstance(v, bool)
    if isinstance(v, float) and math.isfinite(v) and v == int(v):
        v, ok = int(v), True
    if not ok or v < 0:
        raise DawnDataError(path, f"line {line}: {name} must be a non-negative integer, got {v!r}")
    return int(v)


def _number(d: dict, key: str, path: Path | str, line: int, required: bool = False) -> float | None:
    if key not in d or d[key] is None:
        if required:
            raise DawnDataError(path, f"line {line}: missing {key}")
        return None
    v = d[key]
    try:
        f = float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan
    except OverflowError:  # an integer beyond float range
        f = math.nan
    if not math.isfinite(f):
        raise DawnDataError(path, f"line {line}: {key} must be a finite number, got {v!r}")
    return f


def _flag(d: dict, key: str, path: Path | str, line: int) -> bool | None:
    if key not in d or d[key] is None:
        return None
    if not isinstance(d[key], bool):
        raise DawnDataError(path, f"line {line}: {key} must be true or false, got {d[key]!r}")
    return d[key]


def _numbers(value: object, shape: tuple[int, ...]) -> list | None:
    """The leaves of `value` in row-major order where it is nested lists of `shape` whose leaves are
    finite JSON numbers (int or float, not bool), else None."""
    if type(value) is not list or len(value) != shape[0]:
        return None
    if len(shape) == 1:
        for v in value:
            if type(v) is int:
                if not -_FLOAT_MAX <= v <= _FLOAT_MAX:  # no float64 holds it
                    return None
            elif type(v) is not float or not math.isfinite(v):
                return None
        return value
    out: list = []
    for row in value:
        leaves = _numbers(row, shape[1:])
        if leaves is None:
            return None
        out += leaves
    return out


def _array(d: dict, key: str, shapes: tuple[tuple[int, ...], ...], path: Path | str, line: int):
    """The field as a float array of one of `shapes`, or None where absent."""
    if key not in d or d[key] is None:
        return None
    for shape in shapes:  # plain Python: 7 small arrays per record, 20 records a second of video
        leaves = _numbers(d[key], shape)
        if leaves is not None:
            return np.array(leaves, dtype=np.float64).reshape(shape)
    want = " or ".join("x".join(map(str, s)) for s in shapes)
    raise DawnDataError(path, f"line {line}: {key} must be a finite {want} array of numbers")


@dataclass(frozen=True)
class StateRecord:
    """What the reader uses of one states/*.jsonl record (units as in the file)."""

    frame_id: int | None
    line: int
    timestamp: float  # in the file's unit (ms in the release)
    v_ego: float  # m/s
    a_ego: float | None  # m/s^2, longitudinal
    steering_deg: float | None  # steering-wheel angle, left positive
    left_blinker: bool | None
    right_blinker: bool | None
    velocity_calib: np.ndarray | None  # (3,) m/s, x forward, y right, z down
    acceleration_calib: np.ndarray | None  # (3,) m/s^2, same frame
    angular_velocity_calib: np.ndarray | None  # (3,) rad/s, same frame
    orientation_ned: np.ndarray | None  # (3,) roll, pitch, yaw (clockwise from north), rad
    position_ecef: np.ndarray | None  # (3,) m
    intrinsic: np.ndarray | None  # (3, 3)
    extrinsic: np.ndarray | None  # (4, 4) ego -> camera


def parse_state(value: object, path: Path | str, line: int) -> StateRecord:
    """One states record (either shape) -> StateRecord; DawnDataError naming the line if malformed."""
    frame_id, body = split_frame_record(value, path, line)
    ego = body.get("ego_state", body)
    if not isinstance(ego, dict):
        raise DawnDataError(path, f"line {line}: ego_state must be a JSON object")
    ts = _number(ego, "timestamp", path, line)
    if ts is None:
        ts = _number(body, "timestamp", path, line, required=True)
    extrinsic = _array(body, "extrinsic_matrix", ((4, 4), (3, 4)), path, line)
    if extrinsic is not None and extrinsic.shape == (3, 4):
        extrinsic = np.vstack([extrinsic, [0.0, 0.0, 0.0, 1.0]])
    vec = ((3,),)
    return StateRecord(
        frame_id=frame_id,
        line=line,
        timestamp=ts,
        v_ego=_number(ego, "vEgo", path, line, required=True),
        a_ego=_number(ego, "aEgo", path, line),
        steering_deg=_number(ego, "steeringAngleDeg", path, line),
        left_blinker=_flag(ego, "leftBlinker", path, line),
        right_blinker=_flag(ego, "rightBlinker", path, line),
        velocity_calib=_array(ego, "velocities_calib", vec, path, line),
        acceleration_calib=_array(ego, "accelerations_calib", vec, path, line),
        angular_velocity_calib=_array(ego, "angular_velocities_calib", vec, path, line),
        orientation_ned=_array(ego, "orientations_ned", vec, path, line),
        position_ecef=_array(ego, "positions_ecef", vec, path, line),
        intrinsic=_array(body, "intrinsic_matrix", ((3, 3),), path, line),
        extrinsic=extrinsic,
    )


@dataclass(frozen=True)
class CaptionRecord:
    frame_id: int | None
    line: int
    plain_caption: str | None
    weather: str | None
    road: str | None


def parse_caption(value: object, path: Path | str, line: int) -> CaptionRecord:
    """One captions record (either shape) -> CaptionRecord."""
    frame_id, body = split_frame_record(value, path, line)
    text = {}
    for key in ("plain_caption", "weather", "road"):
        v = body.get(key)
        if v is not None and not isinstance(v, str):
            raise DawnDataError(path, f"line {line}: {key} must be a string, got {type(v).__name__}")
        text[key] = v
    return CaptionRecord(frame_id, line, text["plain_caption"], text["weather"], text["road"])


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise DawnDataError(path, f"not UTF-8 text ({e.reason} at byte {e.start})") from None


def _in_frame_order(records: list, path: Path, what: str) -> list:
    """Records sorted by frame id (a record without one is frame = its position); ids must be 0..N-1."""
    ids = [r.frame_id if r.frame_id is not None else i for i, r in enumerate(records)]
    seen: dict[int, int] = {}
    for r, fid in zip(records, ids):
        if fid in seen:
            raise DawnDataError(
                path, f"line {r.line}: frame {fid} repeats the {what} record of line {seen[fid]}"
            )
        seen[fid] = r.line
    order = sorted(range(len(records)), key=lambda i: ids[i])
    missing = sorted(set(range(len(records))) - set(ids))
    if missing:
        raise DawnDataError(
            path, f"{what} records skip frame {missing[0]} (frame ids must be 0..{len(records) - 1})"
        )
    return [records[i] for i in order]


def read_states(path: Path) -> list[StateRecord]:
    """All state records of a scene in frame order."""
    records = [parse_state(v, path, line) for line, v in iter_json_records(_read_text(path), path)]
    if not records:
        raise DawnDataError(path, "states file has no records")
    return _in_frame_order(records, path, "state")


def read_captions(path: Path) -> list[CaptionRecord]:
    records = [parse_caption(v, path, line) for line, v in iter_json_records(_read_text(path), path)]
    return _in_frame_order(records, path, "caption")


# ---------------------------------------------------------------------------------------------
# Poses


def _step_rates(t: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Causal derivatives of samples f (N, ...) for the trapezoid's end corrections.

    The first sample has no past; the step from it to the second may read the second (the pose it
    yields is at the second's time), so it borrows that sample's derivative.
    """
    if len(t) < 2:
        return np.zeros_like(f)
    df = causal_rate(t, f)
    df[0] = df[1]
    return df


def integrate_corrected_trapezoid(t: np.ndarray, f: np.ndarray, df: np.ndarray) -> np.ndarray:
    """Running integral of samples f (N, ...) with derivatives df, 0 at t[0] (fourth-order accurate)."""
    h = np.diff(t).reshape((-1,) + (1,) * (f.ndim - 1))
    steps = h / 2 * (f[:-1] + f[1:]) + h * h / 12 * (df[:-1] - df[1:])
    return np.concatenate([np.zeros((1,) + f.shape[1:]), np.cumsum(steps, axis=0)])


def integrate_path(
    t: np.ndarray,
    velocity: np.ndarray,
    yaw: np.ndarray | None = None,
    yaw_rate: np.ndarray | None = None,
    acceleration: np.ndarray | None = None,
    yaw0: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dead-reckoned (x, y, yaw) from ego-frame velocity (N, 2) (x forward, y left) at times t (N,) s.

    The heading is `yaw` (N,) where given, else yaw0 plus the integral of `yaw_rate` (N,). The
    velocity's time derivative in the local frame uses the ego-frame kinematic `acceleration` (N, 2)
    where given (g' = R(yaw) a), causal derivatives of the local-frame velocity otherwise. Pose k
    depends on the samples 0..k only.
    """
    t = np.asarray(t, dtype=np.float64)
    velocity = np.asarray(velocity, dtype=np.float64)
    if yaw is None:
        if yaw_rate is None:
            raise ValueError("need a heading or a yaw rate")
        w = np.asarray(yaw_rate, dtype=np.float64)
        yaw = yaw0 + integrate_corrected_trapezoid(t, w, _step_rates(t, w))
    yaw = np.unwrap(np.asarray(yaw, dtype=np.float64))
    g = np.stack(rotate_from_ego(velocity[:, 0], velocity[:, 1], yaw), axis=1)  # (N, 2) local frame
    if acceleration is not None:
        acceleration = np.asarray(acceleration, dtype=np.float64)
        dg = np.stack(rotate_from_ego(acceleration[:, 0], acceleration[:, 1], yaw), axis=1)
    else:
        dg = _step_rates(t, g)
    xy = integrate_corrected_trapezoid(t, g, dg)
    return xy[:, 0], xy[:, 1], yaw


def _forward_ned(rpy: np.ndarray) -> np.ndarray:
    """(N, 3) the device x axis in NED for [roll, pitch, yaw] (N, 3), R = Rz(yaw) Ry(pitch) Rx(roll)."""
    pitch, yaw = rpy[:, 1], rpy[:, 2]
    return np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)], axis=1)


def ecef_local_poses(ecef: np.ndarray, rpy_ned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 3) east-north-up on the tangent plane of ecef[0], and headings (N,) in that plane."""
    lat0, lon0 = ecef_to_geodetic(ecef[0])
    enu_from_ecef = ecef_from_ned(lat0, lon0).T[[1, 0, 2]] * np.array([[1.0], [1.0], [-1.0]])
    enu = (ecef - ecef[0]) @ enu_from_ecef.T
    fwd = _forward_ned(rpy_ned)
    yaw = np.empty(len(ecef))
    for k in range(len(ecef)):
        h = enu_from_ecef @ (ecef_from_ned(*ecef_to_geodetic(ecef[k])) @ fwd[k])
        yaw[k] = math.atan2(h[1], h[0])
    return enu, np.unwrap(yaw)


# ---------------------------------------------------------------------------------------------
# Video: one decoder per log, moving forward as frames are asked for


class SequentialFrames:
    """Frames of one video decoded front to back on request; only the current frame is held.

    Asking for an earlier frame than the last one restarts the decoder from the beginning.
    """

    def __init__(self, path: Path, count: int) -> None:
        self.path = path
        self.count = count
        self._container = None
        self._decoded = None
        self._next = 0  # index of the frame the decoder yields next

    def _open(self) -> None:
        self.close()
        try:
            self._container = av.open(str(self.path))
            stream = self._container.streams.video[0]
            threaded_decoding(stream)
            self._decoded = self._container.decode(stream)
        except (av.error.FFmpegError, IndexError) as e:
            raise DawnDataError(self.path, f"cannot decode video: {e}") from None
        self._next = 0

    def frame(self, k: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of frame k (0-based, presentation order)."""
        if self._decoded is None or k < self._next:
            self._open()
        try:
            for vf in self._decoded:
                index = self._next
                self._next += 1
                if index == k:
                    rgb = vf.to_ndarray(format="rgb24")
                    if self._next >= self.count:
                        self.close()
                    return rgb
        except av.error.FFmpegError as e:
            raise DawnDataError(self.path, f"video does not decode at frame {self._next}: {e}") from None
        n = self._next
        self.close()
        raise DawnDataError(self.path, f"video ends after {n} frames; frame {k} was asked for")

    def loader(self, k: int) -> Callable[[], np.ndarray]:
        return lambda: self.frame(k)

    def close(self) -> None:
        if self._container is not None:
            self._container.close()
        self._container, self._decoded = None, None


def probe_video(path: Path) -> tuple[int, int, int]:
    """(width, height, frame count) of an MP4, from its header (demuxing when the header has no count)."""
    try:
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            w, h, n = s.codec_context.width, s.codec_context.height, s.frames
            if not n:
                n = sum(1 for p in c.demux(s) if p.size > 0)
    except (av.error.FFmpegError, IndexError) as e:
        raise DawnDataError(path, f"cannot open video: {e}") from None
    if not (w and h and n):
        raise DawnDataError(path, "video has no frames")
    return int(w), int(h), int(n)


# ---------------------------------------------------------------------------------------------
# Options


def _choice(name: str, value: object, choices: tuple[str, ...], where: Path) -> str:
    v = str(value).strip().lower()
    if v not in choices:
        raise DawnDataError(where, f"option {name} must be one of {', '.join(choices)}, got {value!r}")
    return v


def _number_option(name: str, value: object, where: Path, upper: float = math.inf) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise DawnDataError(where, f"option {name} must be a number, got {value!r}") from None
    if not (0.0 <= v <= upper) or not math.isfinite(v):
        raise DawnDataError(where, f"option {name} must be in [0, {upper}], got {value!r}")
    return v


class CovlaSource(Source):
    """Scenes of a CoVLA release (or of the synthetic corpus written in its format)."""

    name = "covla"
    OPTIONS = ("pose", "yaw", "command", "timestamp_unit", "wheelbase", "steer_ratio", "val_fraction",
               "test_fraction")  # fmt: skip

    def __init__(
        self,
        root: Path,
        pose: str = "odometry",
        yaw: str = "auto",
        command: str = "blinkers",
        timestamp_unit: str = "ms",
        wheelbase: float | str = 2.7,
        steer_ratio: float | str = 15.0,
        val_fraction: float | str = 0.0,
        test_fraction: float | str = 0.0,
        **options: object,
    ) -> None:
        super().__init__(root, **options)
        self.pose = _choice("pose", pose, ("odometry", "ecef"), self.root)
        self.yaw = _choice("yaw", yaw, ("auto", "orientation", "yaw_rate", "steering"), self.root)
        self.command = _choice("command", command, ("blinkers", "none"), self.root)
        self.timestamp_unit = _choice("timestamp_unit", timestamp_unit, tuple(TIMESTAMP_SCALE_US), self.root)
        self.wheelbase = _number_option("wheelbase", wheelbase, self.root)
        self.steer_ratio = _number_option("steer_ratio", steer_ratio, self.root)
        if self.wheelbase == 0 or self.steer_ratio == 0:
            raise DawnDataError(self.root, "options wheelbase and steer_ratio must be positive")
        self.val_fraction = _number_option("val_fraction", val_fraction, self.root, 1.0)
        self.test_fraction = _number_option("test_fraction", test_fraction, self.root, 1.0)
        if self.val_fraction + self.test_fraction > 1.0:
            raise DawnDataError(self.root, "val_fraction + test_fraction must not exceed 1")

    def list_logs(self) -> list[str]:
        states = self.root / "states"
        if not states.is_dir():
            raise DawnDataError(self.root, "no states/ folder: not a CoVLA root")
        # "._*" are macOS sidecar files that copies to FAT / exFAT drives leave next to each file
        names = sorted(p.stem for p in states.glob("*.jsonl") if not p.name.startswith("."))
        if not names:
            raise DawnDataError(states, "no scene .jsonl files")
        return names

    def split_of(self, scene: str) -> str:
        """train / val / test by a hash of the scene id (CoVLA publishes no split)."""
        u = int.from_bytes(hashlib.sha1(scene.encode()).digest()[:8], "big") / 2.0**64
        if u < self.val_fraction:
            return "val"
        return "test" if u < self.val_fraction + self.test_fraction else "train"

    def _video(self, scene: str) -> Path:
        path = self.root / "videos" / f"{scene}.mp4"
        if not path.is_file():
            raise SkipLog(scene, f"no video {path.relative_to(self.root)}")
        if path.stat().st_size == 0:
            raise SkipLog(scene, f"video {path.relative_to(self.root)} is empty (0 bytes)")
        return path

    def _camera(self, states: list[StateRecord], path: Path, width: int, height: int) -> Camera:
        first = states[0]
        if first.intrinsic is None or first.extrinsic is None:
            raise DawnDataError(
                path, f"line {first.line}: the first record lacks intrinsic_matrix / extrinsic_matrix"
            )
        K, E = first.intrinsic, first.extrinsic
        if not (0.0 < K[0, 2] < width and 0.0 < K[1, 2] < height and K[0, 0] > 0 and K[1, 1] > 0):
            raise DawnDataError(
                path, f"intrinsic_matrix does not fit the {width}x{height} video: {K.tolist()}"
            )
        if abs(np.linalg.det(E[:3, :3]) - 1.0) > 1e-3:
            raise DawnDataError(path, "extrinsic_matrix rotation is not a rotation (det != 1)")
        return Camera(CAMERA, width, height, K, np.linalg.inv(E))

    def _heading_source(self, states: list[StateRecord], path: Path) -> str:
        have = {
            "orientation": all(s.orientation_ned is not None for s in states),
            "yaw_rate": all(s.angular_velocity_calib is not None for s in states),
            "steering": all(s.steering_deg is not None for s in states),
        }
        if self.yaw != "auto":
            if not have[self.yaw]:
                field = {"orientation": "orientations_ned", "yaw_rate": "angular_velocities_calib",
                         "steering": "steeringAngleDeg"}[self.yaw]  # fmt: skip
                raise DawnDataError(path, f"yaw={self.yaw} needs {field} in every record")
            return self.yaw
        for source in ("orientation", "yaw_rate", "steering"):
            if have[source]:
                return source
        raise DawnDataError(path, "no heading information: records lack orientations_ned, "
                                  "angular_velocities_calib and steeringAngleDeg")  # fmt: skip

    def _times_us(self, states: list[StateRecord], path: Path) -> np.ndarray:
        """(N,) int64 microseconds, strictly increasing in frame order."""
        scale = TIMESTAMP_SCALE_US[self.timestamp_unit]
        for s in states:
            if not 0 <= s.timestamp * scale < 2**62:
                raise DawnDataError(path, f"line {s.line}: timestamp {s.timestamp:g} is out of range")
        t_us = np.array([round(s.timestamp * scale) for s in states], np.int64)
        bad = np.flatnonzero(np.diff(t_us) <= 0)
        if len(bad):
            a, b = states[bad[0]], states[bad[0] + 1]
            word = "repeats" if t_us[bad[0] + 1] == t_us[bad[0]] else "goes back from"
            raise DawnDataError(
                path, f"line {b.line}: timestamp {b.timestamp:g} {word} line {a.line}'s {a.timestamp:g}"
            )
        return t_us

    def _signals(self, states: list[StateRecord], heading: str) -> dict[str, np.ndarray | None]:
        """Ego-frame (x forward, y left, yaw left positive) velocity (N, 2), kinematic acceleration
        (N, 2), yaw rate (N,) and NED roll / pitch / yaw (N, 3) of the states; None where absent."""

        def stacked(field: str) -> np.ndarray | None:
            values = [getattr(s, field) for s in states]
            return None if any(v is None for v in values) else np.stack(values)

        u = np.array([s.v_ego for s in states])
        calib_v = stacked("velocity_calib") if heading != "steering" else None
        calib_a = stacked("acceleration_calib") if calib_v is not None else None
        calib_w = stacked("angular_velocity_calib")
        flip = np.array([1.0, -1.0])  # calibrated frame y right -> ego frame y left
        if heading == "steering":
            delta = np.radians([s.steering_deg for s in states]) / self.steer_ratio
            yaw_rate = u * np.tan(delta) / self.wheelbase
        else:
            yaw_rate = None if calib_w is None else -calib_w[:, 2]  # z down -> left positive
        return {
            # without calibrated velocities the reference point moves along its heading (no slip)
            "velocity": calib_v[:, :2] * flip if calib_v is not None else np.stack([u, 0 * u], axis=1),
            "lateral_known": calib_v is not None,
            "acceleration": None if calib_a is None else calib_a[:, :2] * flip,
            "yaw_rate": yaw_rate,
            "rpy": stacked("orientation_ned"),
        }

    def poses(self, states: list[StateRecord], path: Path) -> dict[str, np.ndarray]:
        """Local poses and ego-frame dynamics (N,) of a scene's states (see the module docstring)."""
        t_us = self._times_us(states, path)
        t = (t_us - t_us[0]) * 1e-6
        heading = self._heading_source(states, path)
        sig = self._signals(states, heading)
        velocity, acceleration, yaw_rate, rpy = (
            sig["velocity"],
            sig["acceleration"],
            sig["yaw_rate"],
            sig["rpy"],
        )
        if self.pose == "ecef":
            ecef = [s.position_ecef for s in states]
            if rpy is None or any(p is None for p in ecef):
                raise DawnDataError(
                    path, "pose=ecef needs positions_ecef and orientations_ned in every record"
                )
            try:
                enu, yaw = ecef_local_poses(np.stack(ecef), rpy)
            except ValueError as e:
                raise DawnDataError(path, f"positions_ecef: {e}") from None
            x, y, z = enu[:, 0], enu[:, 1], enu[:, 2]
        else:
            # NED yaw (clockwise from north) -> counter-clockwise from east
            yaw = math.pi / 2 - rpy[:, 2] if heading == "orientation" else None
            yaw0 = 0.0 if rpy is None else math.pi / 2 - float(rpy[0, 2])
            x, y, yaw = integrate_path(t, velocity, yaw, yaw_rate, acceleration, yaw0)
            z = np.zeros_like(x)
        if yaw_rate is None:
            yaw_rate = causal_rate(t, yaw)
        if acceleration is not None:
            ax, ay = acceleration[:, 0], acceleration[:, 1]
        else:
            # CAN's aEgo is the speed's rate of change; the lateral part is centripetal (no slip)
            a_long = np.array([np.nan if s.a_ego is None else s.a_ego for s in states])
            ax, ay = a_long - yaw_rate * velocity[:, 1], yaw_rate * velocity[:, 0]
        nan = np.full(len(t), np.nan)
        return {
            "t_us": t_us, "x": x, "y": y, "z": z, "yaw": yaw, "vx": velocity[:, 0],
            "vy": velocity[:, 1] if sig["lateral_known"] else nan, "ax": ax, "ay": ay, "yaw_rate": yaw_rate,
        }  # fmt: skip

    def _command(self, s: StateRecord) -> int | None:
        if self.command == "none" or s.left_blinker is None or s.right_blinker is None:
            return None
        if s.left_blinker and s.right_blinker:
            return 3  # hazard lights: no intent
        return 0 if s.left_blinker else 2 if s.right_blinker else 1

    def read_log(self, log: str) -> LogRecord:
        states_path = self.root / "states" / f"{log}.jsonl"
        if not states_path.is_file():
            raise DawnDataError(states_path, "states file not found")
        video_path = self._video(log)
        states = read_states(states_path)
        width, height, count = probe_video(video_path)
        if len(states) != count:
            raise DawnDataError(
                states_path, f"has {len(states)} state records but {video_path.name} has {count} frames"
            )
        camera = self._camera(states, states_path, width, height)
        p = self.poses(states, states_path)

        captions_path = self.root / "captions" / f"{log}.jsonl"
        captions = read_captions(captions_path) if captions_path.is_file() else []
        if len(captions) > count:
            raise DawnDataError(
                captions_path, f"has {len(captions)} caption records for {count} video frames"
            )

        def value(name: str, i: int) -> float | None:
            v = float(p[name][i])
            return v if math.isfinite(v) else None

        video = SequentialFrames(video_path, count)
        frames = []
        for i in range(count):
            frames.append(
                FrameRecord(
                    timestamp_us=int(p["t_us"][i]),
                    ego_x=float(p["x"][i]),
                    ego_y=float(p["y"][i]),
                    ego_z=float(p["z"][i]),
                    ego_yaw=float(p["yaw"][i]),
                    image=video.loader(i),
                    ego_vx=value("vx", i),
                    ego_vy=value("vy", i),
                    ego_ax=value("ax", i),
                    ego_ay=value("ay", i),
                    ego_yaw_rate=value("yaw_rate", i),
                    driving_command=self._command(states[i]),
                    agents=None,
                    caption=captions[i].plain_caption if i < len(captions) else None,
                    source_token=f"{log}/{i}",
                    image_path=str(video_path),
                )
            )
        date = _DATE.match(log)
        return LogRecord(
            log_id=log,
            source=self.name,
            split=self.split_of(log),
            camera=camera,
            frames=frames,
            date=date.group(1) if date else None,
            description=_describe(captions),
            source_path=str(states_path),
        )


def _describe(captions: list[CaptionRecord]) -> str | None:
    """The scene's most frequent weather and road labels, e.g. 'sunny, wide road'."""
    parts = []
    for field in ("weather", "road"):
        labels = Counter(getattr(c, field) for c in captions if getattr(c, field))
        if labels:
            parts.append(labels.most_common(1)[0][0])
    return ", ".join(parts) or None
