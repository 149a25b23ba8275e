"""The ego state at each camera frame, from the pose stream: causal, never a pose after the image.

A frame's state is that of the latest pose message stamped at or before the image, advanced to the
image's stamp (dead reckoning over at most MAX_POSE_AGE_S, at that pose's velocity, acceleration
and yaw rate, held constant; an image exactly on a pose stamp takes the pose as it is). The pose's
dynamics are the Odometry twist where the topic carries one (`velocity=twist`), else causal
derivatives of the poses at the stream's own rate (`kinematics`); acceleration is the causal
derivative of that velocity. Images with no pose before them, with only an older one, or whose
pose has no velocity yet (the stream's first pose, when the image is after it) are dropped.
"""

from __future__ import annotations

import math

import numpy as np

from dawn_data.geometry import rotate_from_ego, wrap_angle
from dawn_data.kinematics import causal_ego_dynamics, causal_rate
from dawn_data.records import FrameRecord
from dawn_data.sources.mcap.options import McapOptions
from dawn_data.sources.mcap.recording import ImageStream, Recording

MAX_POSE_AGE_S = 0.5  # the longest an image may follow its pose (one frame period of the dataset)
DYNAMICS = ("vx", "vy", "ax", "ay", "yaw_rate")


def pose_dynamics(
    t_s: np.ndarray, xy: np.ndarray, yaw: np.ndarray, twist: np.ndarray | None
) -> dict[str, np.ndarray]:
    """Ego-frame vx, vy, ax, ay, yaw_rate at each pose (N,), from the twist (N, 3: vx, vy, wz) or poses.

    `t_s` seconds, strictly increasing. Every value uses that pose and earlier ones only; what has
    no past (derivatives at the first pose) is NaN.
    """
    if twist is not None:
        vx, vy, wz = twist[:, 0], twist[:, 1], twist[:, 2]
        # a = dv/dt + omega x v: the ego frame turns while the velocity is measured in it
        ax = causal_rate(t_s, vx) - wz * vy
        ay = causal_rate(t_s, vy) + wz * vx
        return {"vx": vx, "vy": vy, "ax": ax, "ay": ay, "yaw_rate": wz}
    return causal_ego_dynamics(t_s, xy[:, 0], xy[:, 1], yaw)


def frames_of(rec: Recording, opts: McapOptions) -> list[FrameRecord]:
    """A frame per image that has a recent pose at or before its stamp (see the module docstring)."""
    t_pose = (rec.pose_t - int(rec.pose_t[0])) * 1e-9
    dyn = pose_dynamics(t_pose, rec.pose_xyz[:, :2], rec.pose_yaw, rec.pose_twist)
    stream = ImageStream(
        rec.path,
        rec.image_channel,
        rec.image_decoder,
        rec.image_log_times,
        opts.validate_crc,
        rec.image_keyframes,
    )
    w, h = rec.image_size
    latest = np.searchsorted(rec.pose_t, rec.image_stamps, side="right") - 1  # (M,) pose at or before
    # video frames before the stream's first keyframe cannot be decoded from what came before them
    first_key = int(np.argmax(rec.image_keyframes)) if rec.image_keyframes is not None else 0
    frames, dropped = [], 0
    for k, j in enumerate(latest):
        if k < first_key:
            continue
        age = (int(rec.image_stamps[k]) - int(rec.pose_t[j])) * 1e-9 if j >= 0 else math.inf
        vx, vy, yaw_rate = (float(dyn[name][j]) for name in ("vx", "vy", "yaw_rate")) if j >= 0 else (0, 0, 0)
        if age > MAX_POSE_AGE_S or (age > 0 and not all(map(math.isfinite, (vx, vy, yaw_rate)))):
            dropped += 1
            continue
        x, y, z = (float(v) for v in rec.pose_xyz[j])
        yaw = float(rec.pose_yaw[j])
        state = {name: float(dyn[name][j]) for name in DYNAMICS}
        if age > 0:  # dead reckoning along the arc's mean heading
            dx, dy = rotate_from_ego(vx * age, vy * age, yaw + yaw_rate * age / 2)
            x, y, yaw = x + float(dx), y + float(dy), yaw + yaw_rate * age
            ax, ay = state["ax"], state["ay"]
            if math.isfinite(ax) and math.isfinite(ay):  # ego-frame dv/dt = a - omega x v
                state["vx"] = vx + (ax + yaw_rate * vy) * age
                state["vy"] = vy + (ay - yaw_rate * vx) * age

        def value(name: str, state=state) -> float | None:
            return state[name] if math.isfinite(state[name]) else None

        log_time = rec.image_log_times[k]
        frames.append(
            FrameRecord(
                timestamp_us=int(rec.image_stamps[k]) // 1000,
                ego_x=x,
                ego_y=y,
                ego_z=z,
                ego_yaw=wrap_angle(yaw),
                image=stream.loader(int(k), w, h),
                ego_vx=value("vx"),
                ego_vy=value("vy"),
                ego_ax=value("ax"),
                ego_ay=value("ay"),
                ego_yaw_rate=value("yaw_rate"),
                source_token=f"{rec.image_channel.topic}@{log_time}",
                image_path=f"{rec.path} ({rec.image_channel.topic} @ {log_time})",
            )
        )
    if first_key:
        rec.notes.append(f"{first_key} video frames before the first keyframe dropped")
    if dropped:
        rec.notes.append(
            f"{dropped} of {len(latest) - first_key} images without a pose (with a velocity) at most "
            f"{MAX_POSE_AGE_S:g} s before them dropped"
        )
    return frames
