"""NAVSIM v1.1's AbstractAgent: a torch Module with name / get_sensor_config / initialize to implement
and compute_trajectory(AgentInput) -> Trajectory (training hooks and lightning callbacks left out)."""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch

from navsim.common.dataclasses import AgentInput, SensorConfig, Trajectory


class AbstractAgent(torch.nn.Module, ABC):
    def __init__(self, requires_scene: bool = False):
        super().__init__()
        self.requires_scene = requires_scene

    @abstractmethod
    def name(self) -> str: ...

    @abstractmethod
    def get_sensor_config(self) -> SensorConfig: ...

    @abstractmethod
    def initialize(self) -> None: ...

    def forward(self, features: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def get_feature_builders(self) -> list:
        raise NotImplementedError("No feature builders. Agent does not support training.")

    def compute_trajectory(self, agent_input: AgentInput) -> Trajectory:
        self.eval()
        features: dict[str, torch.Tensor] = {}
        for builder in self.get_feature_builders():
            features.update(builder.compute_features(agent_input))
        features = {k: v.unsqueeze(0) for k, v in features.items()}
        with torch.no_grad():
            poses = self.forward(features)["trajectory"].squeeze(0).numpy()
        return Trajectory(poses)
