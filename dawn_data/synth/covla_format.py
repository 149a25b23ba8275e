"""The procedural world written as a CoVLA release: 20 fps front videos, per-frame states and captions.

Layout (one scene per simulated log):

    videos/SCENE.mp4       H.265, 20 fps, 482x302 by default: a quarter of the real 1928x1208, same aspect
    states/SCENE.jsonl     one record per video frame: the ego state (CAN signals and the localizer's
                           calibrated-frame kinematics, NED orientation, ECEF position), the 60-point
                           future trajectory in the ego frame, the camera intrinsic and extrinsic matrices
    captions/SCENE.jsonl   one record per video frame: plain_caption, rich_caption, risk, weather, road
                           and the scene flags (tunnel, highway, pedestrian, carrier car) with their rates

Records come in the two shapes the CoVLA releases use, alternating by scene: even scenes are written
like the Mini release (a bare dict per line, the ego state nested under `ego_state`, captions without a
frame id), odd scenes like the full release (`{"FRAME_ID": {...}}` per line, ego state fields flat).

Frames and units follow the corpus: `timestamp` in Unix milliseconds; the calibrated (device) frame is
x forward, y right, z down, so a left turn has a negative z angular velocity; `orientations_ned` is
[roll, pitch, yaw] with yaw clockwise from north; `steeringAngleDeg` is the steering-wheel angle, left
positive; the trajectory is in the ego frame (x forward, y left, z up) and starts at [0, 0, 0]; the
extrinsic matrix maps ego coordinates to camera coordinates (x right, y down, z forward).

The world's plane is placed on the WGS84 tangent plane of a point in Tokyo (one per scene), east = x,
north = y, with the scene's first ego pose at that point. The ego reference point is the world's ego
pose (the box centre). Signals the world does not model are written from simple stand-ins: pedals from
the longitudinal acceleration, steering torque proportional to lateral acceleration, blinkers off (the
ego only follows its lane), gear in drive, weather sunny. Front-car and traffic-light files of the real
release are not written.
"""

from __future__ import annotations

import json
import math
from datetime import datetime, timezone
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from dawn_data.geometry import (
    ecef_from_ned,
    ecef_to_geodetic,
    geodetic_to_ecef,
    matrix_to_euler_zyx,
    rotate_from_ego,
    to_ego_frame,
)
from dawn_data.records import Camera
from dawn_data.staging import atomic_path, staged_folder
from dawn_data.synth import render
from dawn_data.synth.parallel import Progress, map_logs
from dawn_data.synth.world import EGO_WHEELBASE, SynthLog, simulate_log

FPS = 20
IMAGE_SIZE = (482, 302)  # W x H
REAL_IMAGE_SIZE = (1928, 1208)
REAL_FOCAL_PX = 2648.0  # fx = fy of the real front camera at 1928x1208
HFOV_DEG = math.degrees(2.0 * math.atan(REAL_IMAGE_SIZE[0] / 2 / REAL_FOCAL_PX))
CAMERA = "CAM_FRONT"
TRAJECTORY_POINTS = 60  # 3 s at 20 Hz, the current pose first
STEER_RATIO = 15.0  # steering-wheel angle / road-wheel angle
VIDEO_CRF = 28
VIDEO_GOP = 20
# Scenes sit around central Tokyo, a little apart from each other.
TOKYO_LAT_DEG, TOKYO_LON_DEG, TOKYO_ALT_M = 35.6586, 139.7454, 40.0

CATEGORY_WORDS = {"vehicle.car": "car", "vehicle.truck": "truck", "vehicle.bus.rigid": "bus"}


# ---------------------------------------------------------------------------------------------
# Geodesy (WGS84)


def scene_anchor(index: int) -> tuple[float, float, float]:
    """Geodetic point (deg, deg, m) where scene `index` starts."""
    return TOKYO_LAT_DEG + 0.004 * (index % 9), TOKYO_LON_DEG + 0.005 * (index // 9 % 9), TOKYO_ALT_M


# ---------------------------------------------------------------------------------------------
# Camera


def covla_camera(width: int, height: int) -> Camera:
    """The front camera at `width` x `height`, with the real camera's field of view."""
    return render.front_camera(width, height, hfov_deg=HFOV_DEG, name=CAMERA)


def extrinsic_matrix(cam: Camera) -> np.ndarray:
    """(4, 4) ego -> camera transform, the direction CoVLA's extrinsic_matrix maps."""
    return np.linalg.inv(cam.sensor2ego)


# ---------------------------------------------------------------------------------------------
# Records


def _r(v: float, nd: int = 6) -> float:
    return round(float(v), nd)


def state_record(
    frame_id: int,
    ego_state: dict,
    trajectory: np.ndarray,
    intrinsic: np.ndarray,
    extrinsic: np.ndarray,
    wrapped: bool,
) -> dict:
    """One states/*.jsonl record: Mini shape (bare, nested ego_state) or full shape (wrapped, flat)."""
    sample = {
        "trajectory": [[_r(c) for c in p] for p in np.asarray(trajectory)],  # (K, 3) ego frame
        "trajectory_count": int(len(trajectory)),
        "intrinsic_matrix": [[_r(c) for c in row] for row in np.asarray(intrinsic)],  # (3, 3)
        "extrinsic_matrix": [[_r(c, 9) for c in row] for row in np.asarray(extrinsic)],  # (4, 4)
    }
    if wrapped:
        return {str(frame_id): {**ego_state, **sample}}
    return {"ego_state": ego_state, **sample, "frame_id": int(frame_id)}


def caption_record(frame_id: int, caption: dict, wrapped: bool) -> dict:
    """One captions/*.jsonl record; the Mini shape carries no frame id (records are in frame order)."""
    return {str(frame_id): caption} if wrapped else dict(caption)


def dumps(record: dict) -> str:
    return json.dumps(record, separators=(",", ":"))


# ---------------------------------------------------------------------------------------------
# Ego state from the simulated log


class _Ego:
    """The ego signals of one log at the corpus' frames, in the corpus' frames and units."""

    def __init__(self, log: SynthLog, anchor: tuple[float, float, float]) -> None:
        e = log.ego  # (N, 9) x, y, z, yaw, vx, vy, ax, ay, yaw_rate
        self.log = log
        self.x, self.y, self.yaw = e[:, 0], e[:, 1], np.unwrap(e[:, 3])
        self.vx, self.vy, self.ax, self.ay, self.wz = e[:, 4], e[:, 5], e[:, 6], e[:, 7], e[:, 8]
        # Longitudinal acceleration of the speed signal (what CAN reports): the ego-frame kinematic
        # acceleration ax is dvx/dt - yaw_rate * vy.
        self.a_long = self.ax + self.wz * self.vy
        self.steer_deg = self._steering_wheel_deg()
        lat, lon, alt = anchor
        self.anchor_ecef = geodetic_to_ecef(math.radians(lat), math.radians(lon), alt)
        # ENU at the anchor -> ECEF, as the transpose of ECEF -> ENU
        ned = ecef_from_ned(math.radians(lat), math.radians(lon))
        self.ecef_from_enu = np.stack([ned[:, 1], ned[:, 0], -ned[:, 2]], axis=1)

    def _steering_wheel_deg(self) -> np.ndarray:
        """Steering-wheel angle that gives the measured yaw rate in a kinematic bicycle (left positive).

        The yaw rate is vx tan(delta) / L about the rear axle; standing still it says nothing about
        the wheel, so the last moving value is held (the first one before the ego first moves).
        """
        delta = np.full(len(self.vx), np.nan)
        moving = self.vx > 0.5
        delta[moving] = np.arctan(EGO_WHEELBASE * self.wz[moving] / self.vx[moving])
        if not moving.any():
            return np.zeros(len(self.vx))
        idx = np.where(moving, np.arange(len(delta)), 0)
        idx = np.maximum.accumulate(idx)
        first = int(np.argmax(moving))
        idx[:first] = first
        return np.degrees(delta[idx]) * STEER_RATIO

    def state(self, k: int) -> dict:
        log = self.log
        u, v, w = float(self.vx[k]), float(self.vy[k]), float(self.wz[k])
        a_long = float(self.a_long[k])
        psi = float(self.yaw[k])
        c, s = math.cos(psi), math.sin(psi)
        enu = np.array([self.x[k] - self.x[0], self.y[k] - self.y[0], 0.0])
        pos = self.anchor_ecef + self.ecef_from_enu @ enu
        lat, lon = ecef_to_geodetic(pos)
        ecef_ned = ecef_from_ned(lat, lon)
        # device axes (x forward, y right, z down) in ENU, then in ECEF and in the local NED
        enu_device = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])
        ecef_device = self.ecef_from_enu @ enu_device
        ned_device = ecef_ned.T @ ecef_device
        g_vel = np.array([*rotate_from_ego(u, v, psi), 0.0])  # ENU velocity
        brake = min(1.0, max(0.0, -a_long / 6.0)) if a_long < -0.3 else 0.0
        gas = min(1.0, max(0.0, a_long / 2.5)) if a_long > 0.05 else 0.0
        calib_acc = [_r(self.ax[k]), _r(-self.ay[k]), 0.0]
        calib_w = [0.0, 0.0, _r(-w)]
        return {
            "vEgo": _r(u),
            "vEgoRaw": _r(u),
            "aEgo": _r(a_long),
            "steeringAngleDeg": _r(self.steer_deg[k]),
            "steeringTorque": _r(120.0 * float(self.ay[k])),
            "brake": _r(brake),
            "brakePressed": bool(brake > 0.0),
            "gas": _r(gas),
            "gasPressed": bool(gas > 0.0),
            "gearShifter": "drive",
            "leftBlinker": False,
            "rightBlinker": False,
            "orientations_calib": [_r(a, 9) for a in matrix_to_euler_zyx(ned_device)],
            "orientations_ecef": [_r(a, 9) for a in matrix_to_euler_zyx(ecef_device)],
            "orientations_ned": [_r(a, 9) for a in matrix_to_euler_zyx(ned_device)],
            "positions_ecef": [_r(p, 4) for p in pos],
            "velocities_calib": [_r(u), _r(-v), 0.0],
            "velocities_ecef": [_r(c_) for c_ in self.ecef_from_enu @ g_vel],
            "accelerations_calib": calib_acc,
            "accelerations_device": calib_acc,
            "angular_velocities_calib": calib_w,
            "angular_velocities_device": calib_w,
            "timestamp": int(log.t_us[k] // 1000),
        }

    def trajectory(self, k: int) -> np.ndarray:
        """(K, 3) the next K <= 60 ego positions (this one first) in the ego frame at k."""
        j = slice(k, min(k + TRAJECTORY_POINTS, len(self.x)))
        fx, fy = to_ego_frame(self.x[j], self.y[j], float(self.x[k]), float(self.y[k]), float(self.yaw[k]))
        return np.stack([fx, fy, np.zeros_like(fx)], axis=1)


# ---------------------------------------------------------------------------------------------
# Captions from the world's state


COUNT_WORDS = ("No", "One", "Two", "Three", "Four", "Five", "Six", "Seven", "Eight", "Nine")


def _speed_phrase(u: float) -> str:
    """'moving at a moderate speed (8 m/s)': the word agrees with the whole-number speed shown."""
    shown = round(u)
    word = "low" if shown < 4 else "moderate" if shown < 11 else "high"
    return f"moving at a {word} speed ({shown} m/s)"


class _Scene:
    """What the driver sees at each frame of a log (the world's facts), as CoVLA caption fields."""

    def __init__(self, log: SynthLog, ego: _Ego) -> None:
        self.log, self.ego = log, ego
        self.road = "wide road" if log.road.lane_width >= 3.5 else "narrow road"

    def caption(self, k: int) -> dict:
        facts = self.log.facts_at(k)
        u, a, w = float(facts["speed_mps"]), float(self.ego.a_long[k]), float(self.ego.wz[k])
        if u < 0.5:
            motion = "stopped"
        else:
            motion = _speed_phrase(u)
            if a > 0.5:
                motion += ", accelerating"
            elif a < -0.8:
                motion += ", decelerating"
            if abs(w) > 0.04:
                motion += f" and turning {'left' if w > 0 else 'right'}"
        radius, bend_at = facts["bend_radius_m"], facts["bend_distance_m"]
        bend = None if radius is None else "left" if radius > 0 else "right"
        if bend is None:
            where = " on a straight road"
        else:
            sharp = "sharply " if abs(radius) < 120.0 else ""
            where = (
                f" on a road curving {sharp}{bend}"
                if bend_at < 10.0
                else f", approaching a {'sharp ' if sharp else ''}{bend} bend {bend_at:.0f} m ahead"
            )
        plain = f"The ego vehicle is {motion}{where}."

        lead_word = CATEGORY_WORDS.get(facts["lead_category"] or "", "vehicle")
        gap = facts["lead_gap_m"]
        if gap is not None:
            plain += f" It is following a {lead_word} {max(gap, 0.0):.0f} m ahead"
            plain += ", which is braking." if facts["lead_braking"] else "."
        oncoming, parked = int(facts["oncoming_within_50m"]), int(facts["parked_within_50m"])
        if oncoming == 1:
            plain += " An oncoming vehicle is passing."
        elif oncoming:
            count = COUNT_WORDS[oncoming] if oncoming < len(COUNT_WORDS) else str(oncoming)
            plain += f" {count} oncoming vehicles are passing."
        if parked:
            plain += (
                " There are cars parked on the roadside."
                if parked > 1
                else " A car is parked on the roadside."
            )

        if gap is not None and facts["lead_braking"] and gap < 40.0:
            risk = f"to be ready to brake for the slowing {lead_word} ahead"
        elif gap is not None and gap < 2.0 * max(u, 1.0):
            risk = f"to keep a safe distance from the {lead_word} ahead"
        elif bend and u > 8.0:
            risk = f"to slow down for the {bend} bend"
        elif oncoming:
            risk = "to stay in the lane while the oncoming traffic passes"
        else:
            risk = "to keep to the lane and watch the road ahead"
        rich = (
            f"{plain} The weather is sunny and the ego vehicle is driving on a {self.road}."
            f" The driver should be careful {risk}."
        )
        x, y = float(self.ego.x[k]), float(self.ego.y[k])
        carrier = any(
            ag.category in ("vehicle.truck", "vehicle.bus.rigid") and math.hypot(ag.x - x, ag.y - y) < 50.0
            for ag in self.log.agents_at(k)
        )
        return {
            "plain_caption": plain,
            "rich_caption": rich,
            "risk": risk,
            "risk_correct": True,
            "risk_yes_rate": 1.0,
            "weather": "sunny",
            "weather_rate": 1.0,
            "road": self.road,
            "road_rate": 1.0,
            "is_tunnel": False,
            "is_tunnel_yes_rate": 0.0,
            "is_highway": False,
            "is_highway_yes_rate": 0.0,
            "has_pedestrian": False,
            "has_pedestrian_yes_rate": 0.0,
            "has_carrier_car": carrier,
        }


# ---------------------------------------------------------------------------------------------
# Video


def write_hevc(path: Path, frames, width: int, height: int, fps: int = FPS) -> int:
    """Encode RGB frames (H, W, 3) uint8 as an H.265 MP4; single-threaded so bytes are reproducible."""
    count = 0
    with atomic_path(path) as tmp:
        container = av.open(str(tmp), mode="w", format="mp4")
        try:
            stream = container.add_stream("libx265", rate=Fraction(fps))
            stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
            stream.time_base = Fraction(1, fps)
            stream.thread_count = 1
            stream.options = {
                "crf": str(VIDEO_CRF),
                "g": str(VIDEO_GOP),
                "preset": "ultrafast",  # synthetic pictures: speed over compression
                "x265-params": "pools=none:frame-threads=1:log-level=error",
            }
            container.metadata["encoder"] = ""
            for img in frames:
                vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
                vf.pts = count
                count += 1
                for packet in stream.encode(vf):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)
        finally:
            container.close()
    return count


# ---------------------------------------------------------------------------------------------
# Corpus


def scene_name(log: SynthLog) -> str:
    """A CoVLA-style scene id: capture date and time, segment number, first half of the segment."""
    start = datetime.fromtimestamp(int(log.t_us[0]) / 1e6, tz=timezone.utc)
    return f"{start:%Y-%m-%d--%H-%M-%S}--{log.index % 100}_first"


def write_scene(root: Path, log: SynthLog, image_size: tuple[int, int] = IMAGE_SIZE) -> str:
    """Write one simulated log (simulated at FPS) as a scene under `root`; returns the scene id."""
    if abs(log.hz - FPS) > 1e-9:
        raise ValueError(f"CoVLA scenes are {FPS} fps, the log is simulated at {log.hz} Hz")
    name = scene_name(log)
    wrapped = log.index % 2 == 1
    cam = covla_camera(*image_size)
    ego = _Ego(log, scene_anchor(log.index))
    scene = _Scene(log, ego)
    K, E = cam.intrinsics, extrinsic_matrix(cam)

    write_hevc(
        root / "videos" / f"{name}.mp4", (render.render(log, k, cam) for k in range(log.n)), *image_size
    )
    with open(root / "states" / f"{name}.jsonl", "w", encoding="utf-8") as f:
        for k in range(log.n):
            f.write(dumps(state_record(k, ego.state(k), ego.trajectory(k), K, E, wrapped)) + "\n")
    with open(root / "captions" / f"{name}.jsonl", "w", encoding="utf-8") as f:
        for k in range(log.n):
            f.write(dumps(caption_record(k, scene.caption(k), wrapped)) + "\n")
    return name


def write(
    out: Path,
    logs: int = 4,
    seconds: float = 20.0,
    seed: int = 0,
    *,
    scenarios: str = "",
    image_size: tuple[int, int] = IMAGE_SIZE,
    workers: int = 1,
    progress: Progress | None = None,
) -> None:
    """Write `logs` simulated logs of `seconds` each as a CoVLA corpus under `out`.

    Built in a temporary sibling folder and renamed into place (replacing any previous `out`), so a
    failure leaves nothing half-written; the same arguments give byte-identical files, whatever
    `workers` (processes writing logs at once). `scenarios`: the world's scenario families, e.g.
    'light,pedestrian' or 'all' (none by default; dawn_data.synth.scenarios); `progress(done, total)`
    is called as logs finish.
    """
    if image_size[0] % 2 or image_size[1] % 2:
        raise ValueError(f"video size must be even for yuv420p, got {image_size[0]}x{image_size[1]}")
    out = Path(out)
    with staged_folder(out) as tmp:
        for sub in ("videos", "states", "captions"):
            (tmp / sub).mkdir(parents=True)
        jobs = [(tmp, seed, i, seconds, scenarios, image_size) for i in range(logs)]
        map_logs(_write_log, jobs, workers, progress)


def _write_log(
    root: Path, seed: int, index: int, seconds: float, scenarios: str, image_size: tuple[int, int]
) -> None:
    write_scene(root, simulate_log(seed, index, seconds=seconds, hz=FPS, scenarios=scenarios), image_size)
