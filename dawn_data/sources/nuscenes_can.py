"""The nuScenes CAN bus expansion (`can_bus/`), read with the devkit's `NuScenesCanBus`.

The expansion holds, per scene, one JSON file per message type (`scene-0001_pose.json`, ...).
The `pose` message (50 Hz) carries the ego state the planning literature (UniAD, VAD, AD-MLP)
calls "ego status": `vel` and `accel` in the ego vehicle frame (m/s, m/s^2; x forward, y left)
and `rotation_rate` (rad/s, ego frame; z is the yaw rate), each stamped with `utime`, the
microsecond it was measured. A frame at time t takes the latest pose message at or before t
(never one after it), provided it is at most MAX_AGE_US old.

Scenes the devkit lists as having no CAN bus data, scenes without a pose file and scene names the
devkit cannot address give None: the reader then derives the dynamics from the ego poses.
"""

from __future__ import annotations

import json
import math
import re
from functools import lru_cache
from pathlib import Path

import numpy as np

from dawn_data.errors import DawnDataError

MAX_AGE_US = 100_000  # 5 periods of the 50 Hz pose message
FIELDS = ("vel", "accel", "rotation_rate")
_SCENE = re.compile(r"^scene-\d{4}$")  # the only names the devkit's CAN bus API accepts


@lru_cache(maxsize=4)
def _can_bus(root: str):  # -> NuScenesCanBus
    from nuscenes.can_bus.can_bus_api import NuScenesCanBus

    return NuScenesCanBus(dataroot=root)


class CanBusPoses:
    """The `pose` messages of one scene: (M,) stamps and (M, 5) vx, vy, ax, ay, yaw rate."""

    def __init__(self, utime: np.ndarray, state: np.ndarray) -> None:
        order = np.argsort(utime, kind="stable")
        self.utime, self.state = utime[order], state[order]

    def at(self, t_us: int) -> np.ndarray | None:
        """(5,) the latest measurement at or before t_us, None if there is none recent enough."""
        i = int(np.searchsorted(self.utime, t_us, side="right")) - 1
        if i < 0 or t_us - int(self.utime[i]) > MAX_AGE_US:
            return None
        return self.state[i]


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _vector(message: dict, key: str, path: Path, k: int) -> list[float]:
    value = message.get(key)
    if not isinstance(value, list) or len(value) != 3 or not all(_is_number(v) for v in value):
        raise DawnDataError(path, f"pose message {k}: {key!r} must be a list of 3 finite numbers")
    return [float(v) for v in value]


def scene_pose_messages(root: Path, scene: str) -> CanBusPoses | None:
    """The scene's CAN bus pose messages, or None where the corpus has none for it."""
    can_dir = Path(root) / "can_bus"
    path = can_dir / f"{scene}_pose.json"
    if not can_dir.is_dir() or not _SCENE.match(scene) or not path.is_file():
        return None
    api = _can_bus(str(Path(root).resolve()))
    if int(scene[-4:]) in api.can_blacklist:
        return None
    try:
        messages = api.get_messages(scene, "pose", print_warnings=False)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DawnDataError(path, f"CAN bus pose file is not valid JSON ({e})") from None
    except AssertionError:
        raise DawnDataError(path, "CAN bus pose file must hold a JSON list of messages") from None
    if not isinstance(messages, list):
        raise DawnDataError(path, "CAN bus pose file must hold a JSON list of messages")
    utime, state = [], []
    for k, m in enumerate(messages):
        if not isinstance(m, dict) or isinstance(m.get("utime"), bool) or not isinstance(m.get("utime"), int):
            raise DawnDataError(path, f"pose message {k} has no integer 'utime' (microseconds)")
        vel, accel, rate = (_vector(m, key, path, k) for key in FIELDS)
        utime.append(m["utime"])
        state.append([vel[0], vel[1], accel[0], accel[1], rate[2]])
    if not utime:
        return None
    return CanBusPoses(np.array(utime, dtype=np.int64), np.array(state, dtype=np.float64))
