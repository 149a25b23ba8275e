"""NAVSIM `AbstractAgent` adapter, for official (simulator-based) PDM scores of a DAWN planner.

With the navsim package (and nuplan-devkit) installed, NAVSIM's scripts take the shipped agent config
`dawn_model/navsim_config/agent/dawn_agent.yaml` (hydra target `DawnNavsimAgent`, which loads a DAWN run
or checkpoint folder itself through `dawn_model.navsim_planner.DawnPlanner`):

    python navsim/planning/script/run_create_submission_pickle.py \
        'hydra.searchpath=[pkg://dawn_model.navsim_config]' agent=dawn_agent \
        agent.checkpoint_path=runs/stage4 train_test_split=navtest ...

`dawn-model navsim-submission` writes the same submission file from a unified dataset converted from
the OpenScene logs (`dawn_model.navsim_submission`).

The agent asks NAVSIM for the front camera (CAM_F0) over the 4 history frames and no lidar, turns
its `AgentInput` into the inputs DAWN is trained on - a (4, 256, 512, 3) uint8 clip resized the way
the dataset converter resizes (`dawn_data.image.resize_cover`), and the ego status (velocity,
acceleration, yaw rate, driving command, history poses) - and returns the 8 planned poses
(0.5 s apart, rear-axle frame) as a NAVSIM `Trajectory`. The ego status goes through the code path
the converter and training use (`dawn_data.ego_status`): NAVSIM's recorded velocity and
acceleration, the converter's causal yaw rate of the history headings, the same past poses, so a
model scored by NAVSIM sees the inputs it was trained and evaluated on.

This module imports without navsim; only asking for `DawnNavsimAgent` needs it. The conversion
functions below work on any objects shaped like NAVSIM's (`agent_input.ego_statuses[i].ego_pose`,
`.ego_velocity`, `.ego_acceleration`, `.driving_command`, `agent_input.cameras[i].cam_f0.image`).
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dawn_data.commands import UNKNOWN
from dawn_data.ego_status import EGO_STATUS_COLUMNS, navsim_frames, status_vector
from dawn_data.image import resize_cover

NUM_HISTORY = 4
NUM_POSES = 8
POSE_DT = 0.5
IMAGE_SIZE = (512, 256)  # (width, height) of the dataset's videos
NAVSIM_MISSING = (
    "DawnNavsimAgent needs the navsim package and nuplan-devkit "
    "(https://github.com/autonomousvision/navsim); install them to score with NAVSIM's own simulator. "
    "Without them, use dawn_model.eval.pdms (PDMS re-implementation)."
)


@dataclass
class EgoStatusInput:
    """The ego status a DAWN planner is conditioned on, in the current ego frame."""

    velocity: np.ndarray  # (2,) vx, vy (m/s)
    acceleration: np.ndarray  # (2,) ax, ay (m/s^2)
    yaw_rate: float  # rad/s, the causal derivative of the history headings (as the converter's)
    command: int  # 0 left, 1 straight, 2 right, 3 unknown
    history: np.ndarray  # (H, 3) history poses (x, y, yaw), the last one (0, 0, 0)
    features: np.ndarray  # (H, 5) every history frame's EGO_STATUS_COLUMNS

    def vector(self, ego_features: list[str], history_poses: int) -> np.ndarray:
        """(E + 3 P,) float32: the model's ego status input, built as training builds it."""
        columns = [EGO_STATUS_COLUMNS.index(f) for f in ego_features]
        return status_vector(self.features[:, columns], self.history, len(self.history) - 1, history_poses)


PlanFn = Callable[[np.ndarray, EgoStatusInput, int], np.ndarray]  # (clip, status, command) -> (8, 3)


def command_index(one_hot: Any) -> int:
    """NAVSIM's one-hot driving command (left, forward, right, unknown) -> 0..3; all zeros is unknown."""
    v = np.asarray(one_hot, dtype=np.float64).reshape(-1)
    if v.shape != (4,):
        raise ValueError(f"driving command must be a one-hot of 4, got shape {np.asarray(one_hot).shape}")
    return UNKNOWN if not v.any() else int(np.argmax(v))


def front_camera_clip(
    agent_input: Any, num_frames: int = NUM_HISTORY, size: tuple[int, int] = IMAGE_SIZE
) -> np.ndarray:
    """The last `num_frames` front-camera images -> (num_frames, H, W, 3) uint8 at size (W, H)."""
    cameras = list(agent_input.cameras)
    if len(cameras) < num_frames:
        raise ValueError(f"agent input has {len(cameras)} frames of cameras, {num_frames} needed")
    frames = []
    for i, cams in enumerate(cameras[-num_frames:]):
        image = getattr(cams.cam_f0, "image", None)
        if image is None:
            raise ValueError(f"history frame {i}: no CAM_F0 image (is cam_f0 in the sensor config?)")
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"history frame {i}: CAM_F0 image has shape {image.shape}, expected (H, W, 3)")
        if image.dtype != np.uint8:
            image = np.clip(image, 0, 255).astype(np.uint8)
        frames.append(resize_cover(image, size[0], size[1]))
    return np.stack(frames)


def ego_status_input(agent_input: Any, num_frames: int = NUM_HISTORY, dt: float = POSE_DT) -> EgoStatusInput:
    """NAVSIM ego statuses (poses local to the current frame) -> EgoStatusInput."""
    statuses = list(agent_input.ego_statuses)
    if len(statuses) < num_frames:
        raise ValueError(f"agent input has {len(statuses)} ego statuses, {num_frames} needed")
    statuses = statuses[-num_frames:]
    history = np.stack([np.asarray(s.ego_pose, dtype=np.float64).reshape(3) for s in statuses])
    if np.abs(history[-1]).max() > 1e-3:
        raise ValueError(f"the current ego pose must be the origin of the local frame, got {history[-1]}")
    features, history = navsim_frames(
        history,
        np.stack([np.asarray(s.ego_velocity, dtype=np.float64).reshape(2) for s in statuses]),
        np.stack([np.asarray(s.ego_acceleration, dtype=np.float64).reshape(2) for s in statuses]),
        dt,
    )
    return EgoStatusInput(
        velocity=features[-1, 0:2].copy(),
        acceleration=features[-1, 2:4].copy(),
        yaw_rate=float(features[-1, 4]),
        command=command_index(statuses[-1].driving_command),
        history=history,
        features=features,
    )


def trajectory_poses(poses: Any, num_poses: int = NUM_POSES) -> np.ndarray:
    """A planner's output -> (num_poses, 3) float32 poses, checked."""
    arr = np.asarray(poses, dtype=np.float32)
    if arr.shape != (num_poses, 3):
        raise ValueError(f"planner returned poses of shape {arr.shape}, expected ({num_poses}, 3)")
    if not np.isfinite(arr).all():
        raise ValueError("planner returned non-finite poses")
    return arr


def __getattr__(name: str) -> Any:
    # PEP 562: the class is built on first access, so importing this module never needs navsim.
    if name == "DawnNavsimAgent":
        return _agent_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@functools.cache
def _agent_class() -> type:
    try:
        from navsim.agents.abstract_agent import AbstractAgent
        from navsim.common.dataclasses import SensorConfig, Trajectory
        from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling
    except ImportError as exc:
        raise ImportError(NAVSIM_MISSING) from exc

    class DawnNavsimAgent(AbstractAgent):
        """A DAWN planner as a NAVSIM agent (front camera, 4 history frames, 8 poses over 4 s)."""

        def __init__(
            self,
            checkpoint_path: str,
            device: str | None = None,
            rounds: int | None = None,
            seed: int = 0,
            plan_fn: PlanFn | None = None,
            load_planner: Callable[[str], PlanFn] | None = None,
            num_history: int = NUM_HISTORY,
            image_width: int = IMAGE_SIZE[0],
            image_height: int = IMAGE_SIZE[1],
        ) -> None:
            """`checkpoint_path`: a DAWN run or checkpoint folder, loaded on `initialize()` (`device`:
            default GPU if any; `rounds`: interactive rounds K, default the model's). `plan_fn` or
            `load_planner` (checkpoint path -> plan function) replace the DAWN planner."""
            sampling = TrajectorySampling(time_horizon=NUM_POSES * POSE_DT, interval_length=POSE_DT)
            # NAVSIM v1 takes (requires_scene); v2 also takes the trajectory sampling.
            params = inspect.signature(AbstractAgent.__init__).parameters
            super().__init__(**({"trajectory_sampling": sampling} if "trajectory_sampling" in params else {}))
            self._planner_options = {"device": device, "rounds": rounds, "seed": seed}
            self._trajectory_sampling = sampling
            self._checkpoint_path = str(checkpoint_path)
            self._plan = plan_fn
            self._load_planner = load_planner
            self._num_history = num_history
            self._image_size = (image_width, image_height)

        def name(self) -> str:
            return self.__class__.__name__

        def initialize(self) -> None:
            if self._plan is None:
                if not Path(self._checkpoint_path).exists():
                    raise FileNotFoundError(f"{self._checkpoint_path}: checkpoint not found")
                if self._load_planner is not None:
                    self._plan = self._load_planner(self._checkpoint_path)
                else:
                    from dawn_model.navsim_planner import DawnPlanner

                    planner = DawnPlanner(self._checkpoint_path, **self._planner_options)
                    # the clip the model was trained on
                    self._num_history, self._image_size = planner.num_history, planner.image_size
                    self._plan = planner

        def get_sensor_config(self) -> SensorConfig:
            # NAVSIM asks for the config before `initialize()`: the 4 history frames are the most a
            # DAWN clip takes (the encoder's frames, the last ones of those are used)
            frames = max(self._num_history, NUM_HISTORY)
            return dataclasses.replace(SensorConfig.build_no_sensors(), cam_f0=list(range(frames)))

        def compute_trajectory(self, agent_input: Any) -> Trajectory:
            if self._plan is None:
                self.initialize()
            clip = front_camera_clip(agent_input, self._num_history, self._image_size)
            status = ego_status_input(agent_input, self._num_history)
            poses = trajectory_poses(self._plan(clip, status, status.command))
            return Trajectory(poses, self._trajectory_sampling)

    DawnNavsimAgent.__module__ = __name__
    DawnNavsimAgent.__qualname__ = "DawnNavsimAgent"  # pickles by reference through __getattr__
    return DawnNavsimAgent
