"""Options of the MCAP reader (strings from the command line are parsed)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from dawn_data.errors import DawnDataError


def _flag(value: object, name: str, root: Path) -> bool:
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("1", "true", "yes", "on"):
        return True
    if text in ("0", "false", "no", "off"):
        return False
    raise DawnDataError(root, f"option {name} must be true or false, got {value!r}")


def _choice(value: object, name: str, choices: tuple[str, ...], root: Path) -> str:
    text = str(value).strip().lower()
    if text not in choices:
        raise DawnDataError(root, f"option {name} must be one of {', '.join(choices)}, got {value!r}")
    return text


@dataclass(frozen=True)
class McapOptions:
    image_topic: str | None = None
    pose_topic: str | None = None
    calibration_topic: str | None = None
    base_frame: str | None = None
    validate_crc: bool = True
    timestamp: str = "header"  # header | log
    velocity: str = "auto"  # auto | twist | poses
    camera: str = "CAM_FRONT"
    split: str = "train"

    @classmethod
    def parse(cls, options: dict[str, object], root: Path) -> McapOptions:
        unknown = sorted(set(options) - set(cls.__dataclass_fields__))
        if unknown:  # McapSource refuses them first; this guards direct use
            raise DawnDataError(root, f"unknown mcap option(s) {', '.join(unknown)}")
        get = options.get
        text = lambda k: None if get(k) in (None, "") else str(get(k))  # noqa: E731
        return cls(
            image_topic=text("image_topic"),
            pose_topic=text("pose_topic"),
            calibration_topic=text("calibration_topic"),
            base_frame=text("base_frame"),
            validate_crc=_flag(get("validate_crc", True), "validate_crc", root),
            timestamp=_choice(get("timestamp", "header"), "timestamp", ("header", "log"), root),
            velocity=_choice(get("velocity", "auto"), "velocity", ("auto", "twist", "poses"), root),
            camera=str(get("camera", "CAM_FRONT")),
            split=_choice(get("split", "train"), "split", ("train", "val", "test"), root),
        )
