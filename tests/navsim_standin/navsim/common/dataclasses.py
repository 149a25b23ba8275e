"""NAVSIM v1.1's agent-side dataclasses (`navsim.common.dataclasses`): the fields and checks of
Camera, Cameras, Lidar, EgoStatus, AgentInput, Trajectory and SensorConfig, without the loaders."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling


@dataclass
class Camera:
    image: npt.NDArray[np.float32] | None = None
    sensor2lidar_rotation: npt.NDArray[np.float32] | None = None
    sensor2lidar_translation: npt.NDArray[np.float32] | None = None
    intrinsics: npt.NDArray[np.float32] | None = None
    distortion: npt.NDArray[np.float32] | None = None
    camera_path: Path | None = None


@dataclass
class Cameras:
    cam_f0: Camera
    cam_l0: Camera
    cam_l1: Camera
    cam_l2: Camera
    cam_r0: Camera
    cam_r1: Camera
    cam_r2: Camera
    cam_b0: Camera


@dataclass
class Lidar:
    lidar_pc: npt.NDArray[np.float32] | None = None  # (6, n): x, y, z, intensity, ring, lidar id
    lidar_path: Path | None = None


@dataclass
class EgoStatus:
    ego_pose: npt.NDArray[np.float64]  # (3,) x, y, heading; local to the current frame in AgentInput
    ego_velocity: npt.NDArray[np.float32]  # (2,)
    ego_acceleration: npt.NDArray[np.float32]  # (2,)
    driving_command: npt.NDArray[np.int_]  # (4,) one-hot: left, forward, right, unknown
    in_global_frame: bool = False


@dataclass
class AgentInput:
    ego_statuses: list[EgoStatus]
    cameras: list[Cameras]
    lidars: list[Lidar]


@dataclass
class Trajectory:
    poses: npt.NDArray[np.float32]  # (num_poses, 3) local coordinates
    trajectory_sampling: TrajectorySampling = TrajectorySampling(time_horizon=4, interval_length=0.5)

    def __post_init__(self):
        assert self.poses.ndim == 2, "Trajectory poses should have two dimensions for samples and poses."
        assert self.poses.shape[0] == self.trajectory_sampling.num_poses, (
            "Trajectory poses and sampling have unequal number of poses."
        )
        assert self.poses.shape[1] == 3, "Trajectory requires (x, y, heading) at last dim."


@dataclass
class SensorConfig:
    # each: bool (every history frame or none) or the list of history frames to load
    cam_f0: bool | list[int]
    cam_l0: bool | list[int]
    cam_l1: bool | list[int]
    cam_l2: bool | list[int]
    cam_r0: bool | list[int]
    cam_r1: bool | list[int]
    cam_r2: bool | list[int]
    cam_b0: bool | list[int]
    lidar_pc: bool | list[int]

    def get_sensors_at_iteration(self, iteration: int) -> list[str]:
        return [
            name
            for name, include in asdict(self).items()
            if (isinstance(include, bool) and include) or (isinstance(include, list) and iteration in include)
        ]

    @classmethod
    def build_all_sensors(cls, include: bool | list[int] = True) -> SensorConfig:
        return SensorConfig(*([include] * 9))

    @classmethod
    def build_no_sensors(cls) -> SensorConfig:
        return cls.build_all_sensors(include=False)
