"""The MCAP source: one recording per log, its frames from the camera topic (see the package)."""

from __future__ import annotations

import re
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from dawn_data.errors import DawnDataError, SkipLog
from dawn_data.records import Camera, LogRecord
from dawn_data.sources.base import Source
from dawn_data.sources.mcap.ego import frames_of
from dawn_data.sources.mcap.options import McapOptions
from dawn_data.sources.mcap.recording import calibration_matrix, scan_recording

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]")


class McapSource(Source):
    name = "mcap"
    OPTIONS = tuple(McapOptions.__dataclass_fields__)

    def __init__(self, root: Path, **options: object) -> None:
        super().__init__(root, **options)
        self.settings = McapOptions.parse(options, self.root)

    def list_logs(self) -> list[str]:
        """Paths of the `.mcap` files relative to the root, without the suffix, sorted."""
        if not self.root.is_dir():
            raise DawnDataError(self.root, "MCAP root is not a folder")
        logs = sorted(p.relative_to(self.root).with_suffix("").as_posix() for p in self.root.rglob("*.mcap"))
        ids: dict[str, str] = {}
        for log in logs:
            other = ids.setdefault(log_id_for(log), log)
            if other != log:
                raise DawnDataError(self.root, f"recordings {other!r} and {log!r} map to the same log id")
        return logs

    def read_log(self, log: str) -> LogRecord:
        path = self.root / f"{log}.mcap"
        if not path.is_file():
            raise DawnDataError(path, "recording not found")
        rec = scan_recording(path, self.settings)
        frames = frames_of(rec, self.settings)
        if not frames:
            raise SkipLog(log, f"no image has a pose before it ({'; '.join(rec.notes)})")
        w, h = rec.image_size
        k = np.full((3, 3), np.nan)
        if rec.calibration is not None:
            k = calibration_matrix(rec.calibration, w, h)
        sensor2ego = rec.sensor2ego if rec.sensor2ego is not None else np.full((4, 4), np.nan)
        start = datetime.fromtimestamp(int(rec.image_stamps.min()) / 1e9, tz=timezone.utc)
        description = f"camera {rec.image_channel.topic}, ego pose {rec.pose_topic}"
        if rec.notes:
            description += "; " + "; ".join(rec.notes)
        return LogRecord(
            log_id=log_id_for(log),
            source="mcap",
            split=self.settings.split,
            camera=Camera(self.settings.camera, w, h, k, sensor2ego),
            frames=frames,
            date=start.date().isoformat(),
            description=description,
            source_path=str(path),
        )


def log_id_for(log: str) -> str:
    """A file-name-safe log id for a recording's relative path: unsafe characters become '_'."""
    out = _UNSAFE.sub("_", log.replace("/", "__"))
    return out if re.match(r"^[A-Za-z0-9]", out) else f"log{out}"
