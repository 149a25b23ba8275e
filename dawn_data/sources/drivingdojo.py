"""DrivingDojo: front-camera clips with per-frame camera translations, no global pose.

Files (see `dawn_data.synth.drivingdojo_format` for the layout): `meta.json` maps each clip to
its frame JPEGs (`videos`) and its action files (`action_info`, one per frame transition, so
one fewer than the frames); each action file's first line is `[dx dy dz]`, the camera's
position at frame k + 1 in the camera frame of frame k (x right, y down, z forward).
`camera_info_extrinsic_and_intrinsic/CLIP/*.json` holds the intrinsic and the camera -> vehicle
extrinsic; where it is absent, the camera is taken as a `hfov_deg` pinhole at the vehicle origin.

Timestamps. The files have none: frame k is at START + k / fps, with START the clip's start
time in unix seconds where the clip name ends in `_START_END` (the released naming), else 0.
The rate is fixed for the corpus (5 Hz; option `fps`).

Poses. Every clip gets its own frame: the first pose is the origin with heading 0. Later poses
chain the translations; the heading they are rotated by is not recorded and is recovered from
the direction of motion. The reconstruction uses the non-holonomic constraint of a car: its
rear axle moves along its heading. Each translation is first moved from the camera to the rear
axle (the lever arm rotates with the unknown heading change, solved with it), and the heading
change of a step is the one whose path, integrated along the arc, has the measured chord
direction. The heading along a step is first taken as linear in arc length (a circular arc:
chord at half the turn), then refined with the cubic through the headings at the step's end and
the three knots before it (so a changing curvature does not bias the turn), a fixed number of
times. Only poses up to the step's end enter it: a pose never depends on a later translation,
so a clip cut after any frame reconstructs the same poses for the frames it keeps.

Standstill. With no motion the direction of motion is undefined and a car cannot turn, so a
step shorter than STILL_M keeps its heading; a turn is also never larger than `max_curvature`
times the distance travelled, which keeps a creeping vehicle's noisy steps from spinning the
heading. Reversing (the rear axle moving backwards) is a chord pointing backwards.

Ego pose = the vehicle frame of the extrinsic; `rear_axle_x` is the rear axle's x in that
frame (0: the frame is centred on the rear axle). Velocities, accelerations and yaw rate are
causal derivatives of the reconstructed poses (`kinematics`): none for the first frame, whose
past is unknown. The corpus has no agents, driving commands or
captions: those fields are None. Every clip is train (there is no official split).

Bad input: a clip whose frame folder is absent (a part of the release not downloaded), that
lists no action files, or whose action file is missing, is skipped with the reason (the rest of
the corpus converts); a listed frame that is missing, an action file that does not parse, a
corrupt JPEG, or a malformed `meta.json` / camera file raise DawnDataError naming the file.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np

from dawn_data.errors import DawnDataError, SkipLog
from dawn_data.geometry import rotate_from_ego
from dawn_data.jpeg import jpeg_loader, read_jpeg_size
from dawn_data.kinematics import causal_ego_dynamics, seconds
from dawn_data.records import Camera, FrameRecord, LogRecord
from dawn_data.sources.base import Source

META = "meta.json"
CAMERA_DIR = "camera_info_extrinsic_and_intrinsic"
CAMERA_NAME = "CAM_FRONT"
DEFAULT_FPS = 5.0
DEFAULT_HFOV_DEG = 120.0
DEFAULT_MAX_CURVATURE = 0.25  # 1/m: a 4 m turning radius at the rear axle, tighter than any car
STILL_M = 1e-4  # a step shorter than this is standstill: heading kept
MIN_KNOT_M = 0.05  # knots of the heading cubic at least this far apart along the path
REFINE_ITERATIONS = 8
NEWTON_ITERATIONS = 30

# Camera axes (x right, y down, z forward) -> vehicle axes (x forward, y left, z up).
FORWARD_CAMERA = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_ACTION = re.compile(rf"\[\s*({_NUMBER})[\s,]+({_NUMBER})[\s,]+({_NUMBER})\s*\]")
_CLIP_TIMES = re.compile(r"_(\d+(?:\.\d+)?)_(\d+(?:\.\d+)?)$")
_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(6)
GAUSS_U, GAUSS_W = (_GAUSS_X + 1.0) / 2.0, _GAUSS_W / 2.0  # quadrature on [0, 1]


# ---------------------------------------------------------------------------------------------
# Parsing


def parse_action(text: str, path: str | Path | None = None) -> tuple[float, float, float]:
    """(dx, dy, dz) from an action file's text: its first line must be `[dx dy dz]`."""
    line = text.split("\n", 1)[0].strip()
    m = _ACTION.fullmatch(line)
    if m is None:
        shown = line if len(line) <= 60 else line[:57] + "..."
        raise DawnDataError(path, f"first line must be '[dx dy dz]' (three numbers), got {shown!r}")
    return float(m.group(1)), float(m.group(2)), float(m.group(3))


def read_action(path: Path) -> tuple[float, float, float]:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DawnDataError(path, "action file is missing") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise DawnDataError(path, "action file is not UTF-8 text") from None
    return parse_action(text, path)


@dataclass(frozen=True)
class Clip:
    frames: list[str]  # paths relative to the corpus root, in time order
    actions: list[str]  # len(frames) - 1 once checked


def _relative_path(value: object, where: Path, clip: str, key: str) -> str:
    if not isinstance(value, str) or not value:
        raise DawnDataError(where, f"clip {clip!r}: every entry of {key!r} must be a non-empty path string")
    p = PurePosixPath(value)
    if p.is_absolute() or ".." in p.parts:
        raise DawnDataError(where, f"clip {clip!r}: path {value!r} is not inside the corpus root")
    return value


def parse_meta(data: object, where: Path) -> dict[str, Clip]:
    """Clips of a decoded `meta.json`: {clip: {"videos": [paths], "action_info": [paths]}}."""
    if not isinstance(data, dict):
        raise DawnDataError(where, "meta.json must be an object mapping clip names to their files")
    clips = {}
    for name, entry in data.items():
        if not isinstance(entry, dict):
            raise DawnDataError(
                where, f"clip {name!r}: entry must be an object with 'videos' and 'action_info'"
            )
        lists = {}
        for key in ("videos", "action_info"):
            value = entry.get(key)
            if not isinstance(value, list):
                raise DawnDataError(where, f"clip {name!r}: {key!r} must be a list of paths")
            lists[key] = [_relative_path(v, where, name, key) for v in value]
        clips[name] = Clip(lists["videos"], lists["action_info"])
    return clips


def load_meta(root: Path) -> dict[str, Clip]:
    path = root / META
    try:
        data = json.loads(path.read_bytes())
    except FileNotFoundError:
        raise DawnDataError(path, "DrivingDojo meta.json is missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DawnDataError(path, f"not valid JSON ({e})") from None
    return parse_meta(data, path)


def clip_start_us(name: str) -> int | None:
    """Start time (unix microseconds) from a clip name ending in `_START_END` (unix seconds), else None."""
    m = _CLIP_TIMES.search(name)
    if m is None or float(m.group(2)) < float(m.group(1)):
        return None
    return int(round(float(m.group(1)) * 1e6))


def _matrix(value: object, shape: tuple[int, int], path: Path, key: str) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        m = None
    if m is None or m.shape != shape or not np.all(np.isfinite(m)):
        raise DawnDataError(path, f"{key!r} must be a {shape[0]}x{shape[1]} matrix of numbers")
    return m


def parse_camera(data: object, path: Path) -> tuple[np.ndarray, np.ndarray, tuple[int, int] | None]:
    """(K (3, 3), camera -> vehicle (4, 4), (width, height) or None) of a decoded camera file."""
    if not isinstance(data, dict):
        raise DawnDataError(path, "camera file must be a JSON object")
    K = _matrix(data.get("intrinsic"), (3, 3), path, "intrinsic")
    extrinsic = _matrix(data.get("extrinsic"), (4, 4), path, "extrinsic")
    rot = extrinsic[:3, :3]
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or not np.allclose(extrinsic[3], [0, 0, 0, 1]):
        raise DawnDataError(path, "'extrinsic' must be a rigid transform (rotation and translation)")
    size = None
    if "width" in data or "height" in data:
        w, h = data.get("width"), data.get("height")
        if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (w, h)):
            raise DawnDataError(path, "'width' and 'height' must be positive integers")
        size = (w, h)
    return K, extrinsic, size


# ---------------------------------------------------------------------------------------------
# Pose reconstruction


def _lever_shift(dpsi: np.ndarray, lever: np.ndarray) -> np.ndarray:
    """(M, 2) camera displacement due to the rotation alone: (R(dpsi) - I) @ lever."""
    c, s = np.cos(dpsi) - 1.0, np.sin(dpsi)
    return np.stack([c * lever[0] - s * lever[1], s * lever[0] + c * lever[1]], -1)


def _solve_turns(
    cam: np.ndarray, beta: np.ndarray, lever: np.ndarray, back: np.ndarray, max_turn: np.ndarray
) -> np.ndarray:
    """(M,) heading change of each step: the chord of the rear axle points at dpsi / 2 + beta.

    cam (M, 2) are the camera displacements in the vehicle frame of the step's start; the rear
    axle's displacement is cam - (R(dpsi) - I) lever, which reverses direction when `back`.
    """
    sign = np.where(back, -1.0, 1.0)
    den = lever[0] + cam[:, 0] / 2.0
    # small-angle solution as the start: r_y / r_x = dpsi / 2 + beta with r = cam - dpsi * (-ly, lx)
    dpsi = np.where(np.abs(den) > 1e-9, (cam[:, 1] - beta * cam[:, 0]) / np.where(den == 0, 1.0, den), 0.0)
    dpsi = np.clip(dpsi, -max_turn, max_turn)
    for _ in range(NEWTON_ITERATIONS):  # always all of them (see reconstruct_poses)
        r = cam - _lever_shift(dpsi, lever)
        c, s = np.cos(dpsi), np.sin(dpsi)
        dr = np.stack([s * lever[0] + c * lever[1], -c * lever[0] + s * lever[1]], -1)  # d r / d dpsi
        angle = np.arctan2(sign * r[:, 1], sign * r[:, 0])
        g = np.angle(np.exp(1j * (angle - dpsi / 2.0 - beta)))
        norm2 = np.maximum(np.einsum("ij,ij->i", r, r), 1e-18)
        dg = (r[:, 0] * dr[:, 1] - r[:, 1] * dr[:, 0]) / norm2 - 0.5
        step = np.clip(-g / np.where(np.abs(dg) < 1e-12, -0.5, dg), -0.2, 0.2)
        dpsi = np.clip(dpsi + step, -max_turn, max_turn)
    return dpsi


def _knots(S: np.ndarray) -> np.ndarray:
    """Indices of the poses used as knots of the heading cubic: at least MIN_KNOT_M apart."""
    keep = [0]
    for k in range(1, len(S)):
        if S[k] - S[keep[-1]] >= MIN_KNOT_M:
            keep.append(k)
    return np.array(keep)


def _step_shapes(
    S: np.ndarray, psi: np.ndarray, s: np.ndarray, dpsi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Chord angle beyond dpsi / 2 and chord / arc ratio of every step, from the heading cubic.

    Along step k the heading is dpsi_k * u plus the deviation of the cubic through the last four
    knots at or before the step's end (pose k + 1) from its own straight line (u in [0, 1] along
    the arc), integrated by Gauss-Legendre quadrature. A step with three knots behind it uses the
    quadratic through them; with fewer (the first step) it keeps the circular arc. No knot after
    the step's end is used.
    """
    half = dpsi / 2.0
    beta = np.zeros(len(s))
    ratio = np.sinc(half / np.pi)  # a circular arc's chord / arc: sin(half) / half
    knots = _knots(S)
    Sk, Pk = S[knots], psi[knots]
    behind = np.searchsorted(knots, np.arange(1, len(S)), side="right")  # knots at or before pose k + 1
    for m in (3, 4):  # quadratic where only three knots lie behind a step's end, else cubic
        moving = np.flatnonzero((s > 0) & (np.minimum(behind, 4) == m))
        if not len(moving):
            continue
        lo = behind[moving] - m
        u = Sk[lo[:, None] + np.arange(m)] - S[moving, None]  # (M, m) knot positions from the step start
        v = Pk[lo[:, None] + np.arange(m)] - psi[moving, None]  # (M, m) knot headings from the step start

        def poly(x: np.ndarray, u=u, v=v, m=m) -> np.ndarray:  # Lagrange polynomial through (u, v) at x
            out = np.zeros_like(x)
            for i in range(m):
                basis = np.ones_like(x)
                for j in range(m):
                    if j != i:
                        basis *= (x - u[:, j, None]) / (u[:, i, None] - u[:, j, None])
                out += v[:, i, None] * basis
            return out

        sm = s[moving, None]
        x = GAUSS_U[None, :] * sm  # (M, Q) arc positions of the quadrature nodes
        ends = poly(np.concatenate([np.zeros_like(sm), sm], 1))  # (M, 2)
        deviation = poly(x) - ends[:, :1] - (ends[:, 1:] - ends[:, :1]) * GAUSS_U[None, :]
        theta = dpsi[moving, None] * GAUSS_U[None, :] + deviation
        cx, cy = np.cos(theta) @ GAUSS_W, np.sin(theta) @ GAUSS_W
        beta[moving] = np.arctan2(cy, cx) - half[moving]
        ratio[moving] = np.hypot(cx, cy)
    return beta, ratio


def reconstruct_poses(
    steps: np.ndarray,
    lever: np.ndarray,
    rear_axle_x: float = 0.0,
    max_curvature: float = DEFAULT_MAX_CURVATURE,
) -> np.ndarray:
    """(N, 4) x, y, z, yaw of the vehicle frame origin from (N - 1, 3) camera displacements.

    `steps[k]` is the camera's displacement from frame k to k + 1 in the vehicle frame of frame k
    (x forward, y left, z up); `lever` (3,) the camera position in the vehicle frame. The first
    pose is the origin with yaw 0; see the module docstring for the method.
    """
    steps = np.asarray(steps, dtype=np.float64).reshape(-1, 3)
    n = len(steps) + 1
    axle = np.array([rear_axle_x, 0.0])
    arm = np.asarray(lever, dtype=np.float64)[:2] - axle  # camera relative to the rear axle
    cam = steps[:, :2]
    still = np.hypot(cam[:, 0], cam[:, 1]) < STILL_M
    back = cam[:, 0] < 0.0
    beta = np.zeros(n - 1)
    ratio = np.ones(n - 1)
    dpsi = np.zeros(n - 1)
    for _ in range(REFINE_ITERATIONS):
        # the distance travelled bounds the turn: chord / ratio ~ arc length, known to a few percent
        chord_guess = np.hypot(cam[:, 0], cam[:, 1])
        max_turn = np.where(still, 0.0, max_curvature * chord_guess / np.maximum(ratio, 0.5) + 1e-12)
        new = _solve_turns(cam, beta, arm, back, max_turn)
        new[still] = 0.0
        # a fixed number of rounds, not "until converged": a test over the whole clip would make
        # each pose depend on the frames after it, if only in the last bits
        dpsi = new
        rear = cam - _lever_shift(dpsi, arm)
        s = np.where(still, 0.0, np.hypot(rear[:, 0], rear[:, 1]) / ratio)
        psi = np.concatenate([[0.0], np.cumsum(dpsi)])
        S = np.concatenate([[0.0], np.cumsum(s)])
        beta, ratio = _step_shapes(S, psi, s, dpsi)
    rear = np.where(still[:, None], 0.0, cam - _lever_shift(dpsi, arm))  # (N - 1, 2) vehicle frame k
    world = np.stack(rotate_from_ego(rear[:, 0], rear[:, 1], psi[:-1]), -1)
    axle_xy = np.vstack([[0.0, 0.0], np.cumsum(world, 0)])  # (N, 2) rear axle, first one at 0
    # the axle sits at `axle` in the vehicle frame
    origin = axle_xy - np.stack(rotate_from_ego(axle[0], 0.0, psi), -1)
    origin -= origin[0]
    z = np.concatenate([[0.0], np.cumsum(steps[:, 2])])
    return np.column_stack([origin, z, psi])


# ---------------------------------------------------------------------------------------------
# Images


def nominal_intrinsics(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """(3, 3) pinhole with the principal point at the image centre and the given horizontal FoV."""
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------------------------------
# Source


def _float_option(name: str, value: object, low: float | None = None, high: float | None = None) -> float:
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, OverflowError):
        raise DawnDataError(None, f"drivingdojo option {name} must be a number, got {value!r}") from None
    if not math.isfinite(v) or (low is not None and v <= low) or (high is not None and v >= high):
        bounds = f"in ({low}, {high})" if high is not None else f"> {low}"
        raise DawnDataError(None, f"drivingdojo option {name} must be {bounds}, got {value!r}")
    return v


class DrivingDojoSource(Source):
    """Clips of a DrivingDojo release (or of the synthetic corpus written in its format)."""

    name = "drivingdojo"
    OPTIONS = ("fps", "rear_axle_x", "hfov_deg", "max_curvature")

    def __init__(
        self,
        root: Path,
        fps: float | str = DEFAULT_FPS,
        rear_axle_x: float | str = 0.0,
        hfov_deg: float | str = DEFAULT_HFOV_DEG,
        max_curvature: float | str = DEFAULT_MAX_CURVATURE,
        **options: object,
    ) -> None:
        super().__init__(root, **options)
        self.fps = _float_option("fps", fps, 0.0)
        self.rear_axle_x = _float_option("rear_axle_x", rear_axle_x)
        self.hfov_deg = _float_option("hfov_deg", hfov_deg, 0.0, 180.0)
        self.max_curvature = _float_option("max_curvature", max_curvature, 0.0)
        self._meta: dict[str, Clip] | None = None

    @property
    def meta(self) -> dict[str, Clip]:
        if self._meta is None:
            self._meta = load_meta(self.root)
        return self._meta

    def list_logs(self) -> list[str]:
        return sorted(self.meta)

    def _camera(self, log: str, first_frame: Path) -> Camera:
        folder = self.root / CAMERA_DIR / log
        files = sorted(folder.glob("*.json")) if folder.is_dir() else []
        K, extrinsic, size = None, None, None
        if files:
            path = files[0]
            try:
                data = json.loads(path.read_bytes())
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                raise DawnDataError(path, f"camera file is not valid JSON ({e})") from None
            K, extrinsic, size = parse_camera(data, path)
        if size is None:
            size = read_jpeg_size(first_frame)
        if K is None:
            K = nominal_intrinsics(size[0], size[1], self.hfov_deg)
            extrinsic = np.eye(4)
            extrinsic[:3, :3] = FORWARD_CAMERA
        return Camera(CAMERA_NAME, size[0], size[1], K, extrinsic)

    def read_log(self, log: str) -> LogRecord:
        meta_path = self.root / META
        if log not in self.meta:
            raise DawnDataError(meta_path, f"no clip named {log!r}")
        clip = self.meta[log]
        if not clip.frames:
            raise SkipLog(log, "meta.json lists no frames")
        frames = [self.root / p for p in clip.frames]
        if not frames[0].parent.is_dir():
            raise SkipLog(log, f"frame folder {frames[0].parent} is not present")
        for path in frames:
            if not path.is_file():
                raise DawnDataError(path, f"frame listed in meta.json for clip {log} does not exist")
        if len(frames) > 1 and not clip.actions:
            raise SkipLog(log, "meta.json lists no action files: the ego motion is unknown")
        if len(clip.actions) != len(frames) - 1:
            raise DawnDataError(
                meta_path,
                f"clip {log}: {len(clip.actions)} action files for {len(frames)} frames "
                f"(one per frame transition: {len(frames) - 1} expected)",
            )
        actions = [self.root / p for p in clip.actions]
        for path in actions:
            if not path.is_file():
                raise SkipLog(log, f"action file {path} is missing")
        t_cam = np.array([read_action(p) for p in actions], dtype=np.float64).reshape(-1, 3)  # (N - 1, 3)

        camera = self._camera(log, frames[0])
        rot, lever = camera.sensor2ego[:3, :3], camera.sensor2ego[:3, 3]
        steps = t_cam @ rot.T  # (N - 1, 3) camera displacement in the vehicle frame of each step's start
        poses = reconstruct_poses(steps, lever, self.rear_axle_x, self.max_curvature)  # (N, 4)
        start = clip_start_us(log) or 0
        t_us = start + np.round(np.arange(len(frames)) * 1e6 / self.fps).astype(np.int64)
        d = causal_ego_dynamics(seconds(t_us), poses[:, 0], poses[:, 1], poses[:, 3])
        dyn = np.column_stack([d[k] for k in ("vx", "vy", "ax", "ay", "yaw_rate")])  # (N, 5)

        def value(k: int, j: int) -> float | None:
            v = float(dyn[k, j])
            return v if math.isfinite(v) else None

        records = [
            FrameRecord(
                timestamp_us=int(t_us[k]),
                ego_x=float(poses[k, 0]),
                ego_y=float(poses[k, 1]),
                ego_z=float(poses[k, 2]),
                ego_yaw=float(poses[k, 3]),
                image=jpeg_loader(path, (camera.width, camera.height)),
                ego_vx=value(k, 0),
                ego_vy=value(k, 1),
                ego_ax=value(k, 2),
                ego_ay=value(k, 3),
                ego_yaw_rate=value(k, 4),
                driving_command=None,
                agents=None,
                caption=None,
                source_token=clip.frames[k],
                image_path=str(path),
            )
            for k, path in enumerate(frames)
        ]
        return LogRecord(
            log_id=log,
            source=self.name,
            split="train",
            camera=camera,
            frames=records,
            source_path=str(self.root),
        )
