"""nuplan-devkit's TrajectorySampling: two of (num_poses, time_horizon, interval_length) give the third."""

from __future__ import annotations

import math
from dataclasses import dataclass

TOL = 1e-10


@dataclass
class TrajectorySampling:
    num_poses: int | None = None  # poses after the initial state
    time_horizon: float | None = None  # [s]
    interval_length: float | None = None  # [s] between two poses

    def __post_init__(self) -> None:
        if self.num_poses and not isinstance(self.num_poses, int):
            raise ValueError(f"num_poses must be an int, got {type(self.num_poses)}")
        if self.time_horizon:
            self.time_horizon = float(self.time_horizon)
        if self.interval_length:
            self.interval_length = float(self.interval_length)
        n, t, dt = self.num_poses, self.time_horizon, self.interval_length
        if n and t and not dt:
            self.interval_length = t / n
        elif n and dt and not t:
            self.time_horizon = n * dt
        elif t and dt and not n:
            rest = math.fmod(t, dt)
            if not (math.isclose(rest, 0, abs_tol=TOL) or math.isclose(rest, dt, abs_tol=TOL)):
                raise ValueError(f"time_horizon {t} is not a multiple of interval_length {dt}")
            self.num_poses = int(t / dt)
        elif n and t and dt:
            if not math.isclose(n, t / dt, abs_tol=TOL):
                raise ValueError(f"inconsistent sampling: {n} poses, {t} s, {dt} s")
        else:
            raise ValueError(f"cannot initialise: num_poses={n}, time_horizon={t}, interval_length={dt}")

    @property
    def step_time(self) -> float:
        if not self.interval_length:
            raise RuntimeError("Invalid interval length!")
        return self.interval_length

    def __hash__(self) -> int:
        return hash((self.num_poses, self.time_horizon, self.interval_length))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, TrajectorySampling):
            return NotImplemented
        return (
            math.isclose(other.time_horizon, self.time_horizon)
            and math.isclose(other.interval_length, self.interval_length)
            and other.num_poses == self.num_poses
        )
