"""Shared fixtures: a tiny in-memory source registered for the converter tests."""

from __future__ import annotations

import numpy as np
import pytest

from dawn_data import sources
from dawn_data.errors import DawnDataError
from dawn_data.records import Agent, Camera, FrameRecord, LogRecord
from dawn_data.sources.base import Source

pytest_plugins = ["tests.small_datasets"]


def pattern_image(k: int, h: int = 180, w: int = 320) -> np.ndarray:
    """A frame whose content identifies k: a flat colour plus a bar at a k-dependent column."""
    img = np.zeros((h, w, 3), np.uint8)
    img[:] = ((k * 37) % 200 + 20, (k * 91) % 200 + 20, (k * 53) % 200 + 20)
    x0 = (k * 17) % (w - 40)
    img[40:140, x0 : x0 + 40] = 255
    return img


class PatternSource(Source):
    """Logs of a straight drive at 10 Hz with one agent; frame k's image is pattern_image(k)."""

    name = "pattern"
    OPTIONS = ("hz", "broken")  # broken=LOG: that log's reading fails as a corrupt image would
    LOGS = {"log-a": 60, "log-b": 45, "log-short": 6, "log-empty": 0}

    def list_logs(self) -> list[str]:
        return sorted(self.LOGS)

    def read_log(self, log: str) -> LogRecord:
        n = self.LOGS[log]
        if self.options.get("broken") == log:
            raise DawnDataError(self.root / log / "0003.jpg", "corrupt JPEG")
        hz = float(self.options.get("hz", 10.0))
        speed = 5.0
        K = np.array([[160.0, 0, 159.5], [0, 160.0, 89.5], [0, 0, 1]])
        s2e = np.eye(4)
        s2e[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]])
        s2e[:3, 3] = [1.0, 0.0, 1.5]
        cam = Camera("CAM_FRONT", 320, 180, K, s2e)
        frames = []
        for k in range(n):
            t = k / hz
            frames.append(
                FrameRecord(
                    timestamp_us=1_600_000_000_000_000 + int(round(t * 1e6)),
                    ego_x=100.0 + speed * t,
                    ego_y=50.0,
                    ego_z=0.0,
                    ego_yaw=0.0,
                    image=(lambda k=k: pattern_image(k)),
                    ego_vx=speed,
                    ego_vy=0.0,
                    ego_ax=0.0,
                    ego_ay=0.0,
                    ego_yaw_rate=0.0,
                    driving_command=1,
                    agents=[
                        Agent(
                            "t1", "vehicle.car", 120.0 + speed * t, 50.0, 0.8, 4.5, 1.9, 1.6, 0.0, speed, 0.0
                        )
                    ],
                    source_token=f"{log}-{k}",
                )
            )
        return LogRecord(
            log_id=log,
            source="pattern",
            split="val" if log == "log-b" else "train",
            camera=cam,
            frames=iter(frames),
            map_location="flatland",
            source_path=f"{self.root}/{log}",
        )


@pytest.fixture()
def pattern_source(monkeypatch, tmp_path):
    monkeypatch.setitem(sources.SOURCES, "pattern", "tests.conftest:PatternSource")
    src = tmp_path / "pattern_src"
    src.mkdir()
    return src
