"""Reading one recording: the first pass over its messages, its topics, transforms and images."""

from __future__ import annotations

import weakref
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.reader import McapReader, NonSeekingReader, make_reader
from mcap.records import Channel, Schema
from mcap.stream_reader import StreamReader

from dawn_data.errors import DawnDataError, SkipLog
from dawn_data.geometry import quaternion_xyzw_to_matrix, quaternion_xyzw_yaw, transform_matrix
from dawn_data.sources.mcap.messages import (
    CALIBRATION_KINDS,
    CAMERA_KINDS,
    ENCODINGS,
    POSE_KINDS,
    STATIC_KINDS,
    CalibrationMessage,
    ChannelDecoder,
    PoseMessage,
    TransformMessage,
    decode_image,
    schema_kind,
)
from dawn_data.sources.mcap.options import McapOptions
from dawn_data.sources.mcap.video import VideoDecoder, VideoError, frame_info


@contextmanager
def _reading(path: Path) -> Iterator[None]:
    """Any failure of the MCAP library on this file's bytes becomes a DawnDataError naming it."""
    try:
        yield
    except (DawnDataError, SkipLog):
        raise
    except Exception as e:  # noqa: BLE001 - corrupt input makes mcap, zstd and lz4 raise many types
        raise DawnDataError(path, f"corrupt or unreadable MCAP ({type(e).__name__}: {e})") from None


def _message_reader(f, validate_crc: bool) -> McapReader:
    """A reader for one message query. Files without chunk indexes are streamed with our own
    non-seeking reader, because mcap's seeking reader falls back to one that skips CRC checks."""
    f.seek(0)
    reader = make_reader(f, validate_crcs=validate_crc)
    summary = reader.get_summary()
    if summary is None or not summary.chunk_indexes:
        f.seek(0)
        return NonSeekingReader(f, validate_crcs=validate_crc)
    return reader


def _channels(
    path: Path, reader, f, validate_crc: bool
) -> tuple[dict[int, Channel], dict[int, Schema], dict]:
    """Channels, schemas and per-channel message counts, from the summary or, without one, a scan."""
    summary = reader.get_summary()
    if summary is not None and summary.channels:
        counts = dict(summary.statistics.channel_message_counts) if summary.statistics else None
        return dict(summary.channels), dict(summary.schemas), counts
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    counts: dict[int, int] = {}
    f.seek(0)
    for record in StreamReader(f, validate_crcs=validate_crc).records:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif type(record).__name__ == "Message":
            counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
    return channels, schemas, counts


def _topic_list(channels: dict[int, Channel], schemas: dict[int, Schema]) -> str:
    def name(c: Channel) -> str:
        s = schemas.get(c.schema_id)
        return s.name if s is not None else "no schema"

    return (
        ", ".join(f"{c.topic} ({name(c)})" for c in sorted(channels.values(), key=lambda c: c.id)) or "none"
    )


@dataclass
class Recording:
    """What the first pass over one file found: everything but the pixels."""

    path: Path
    image_channel: Channel
    image_decoder: ChannelDecoder
    pose_topic: str
    image_log_times: list[int]  # (M,) MCAP log time of every image message, in read order
    image_keyframes: np.ndarray | None  # (M,) bool: where video decoding may start; None for still images
    image_stamps: np.ndarray  # (M,) int64 ns: header stamps (or log times), per image message
    image_size: tuple[int, int]  # (W, H) of the first image
    image_frame: str
    pose_t: np.ndarray  # (P,) int64 ns, strictly increasing
    pose_xyz: np.ndarray  # (P, 3)
    pose_yaw: np.ndarray  # (P,) unwrapped
    pose_twist: np.ndarray | None  # (P, 3) vx, vy, wz in the base frame
    base_frame: str
    calibration: CalibrationMessage | None
    sensor2ego: np.ndarray | None  # (4, 4)
    notes: list[str] = field(default_factory=list)


def _pick_topic(
    path: Path,
    wanted: str | None,
    kinds: tuple[str, ...],
    what: str,
    channels: dict[int, Channel],
    schemas: dict[int, Schema],
    exclude_static: bool = False,
) -> Channel:
    by_id = sorted(channels.values(), key=lambda c: c.id)

    def kind_of(c: Channel) -> str | None:
        s = schemas.get(c.schema_id)
        return schema_kind(s.name) if s is not None else None

    if wanted is not None:
        for c in by_id:
            if c.topic == wanted:
                if kind_of(c) not in kinds:
                    s = schemas.get(c.schema_id)
                    has = "no schema" if s is None else f"schema {s.name}"
                    raise DawnDataError(path, f"topic {wanted} has {has}; expected {what}")
                return c
        raise DawnDataError(
            path, f"no topic {wanted!r} in the recording; topics: {_topic_list(channels, schemas)}"
        )
    for kind in kinds:
        for c in by_id:
            if kind_of(c) == kind and not (exclude_static and c.topic.endswith("tf_static")):
                return c
    raise DawnDataError(path, f"no {what} topic in the recording; topics: {_topic_list(channels, schemas)}")


def scan_recording(path: Path, opts: McapOptions) -> Recording:
    """First pass: pick the topics, decode every camera and pose message, keep stamps and poses."""
    with _reading(path), open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=opts.validate_crc)
        channels, schemas, counts = _channels(path, reader, f, opts.validate_crc)
        total = sum(counts.values()) if counts is not None else None
        if not channels or total == 0:
            raise SkipLog(path.stem, "recording is empty (no messages)")
        image_ch = _pick_topic(
            path, opts.image_topic, CAMERA_KINDS, "CompressedImage or CompressedVideo", channels, schemas
        )
        what = "ego pose (PoseInFrame, PoseStamped, FrameTransform or Odometry)"
        pose_ch = _pick_topic(path, opts.pose_topic, POSE_KINDS, what, channels, schemas, exclude_static=True)
        decoders = {
            image_ch.id: ChannelDecoder(path, image_ch, schemas.get(image_ch.schema_id)),
            pose_ch.id: ChannelDecoder(path, pose_ch, schemas.get(pose_ch.schema_id)),
        }
        calibration_ids: list[int] = []
        if opts.calibration_topic is not None:
            c = _pick_topic(
                path,
                opts.calibration_topic,
                CALIBRATION_KINDS,
                "camera calibration (CameraCalibration or CameraInfo)",
                channels,
                schemas,
            )
            decoders[c.id] = ChannelDecoder(path, c, schemas.get(c.schema_id))
            calibration_ids.append(c.id)
        for c in sorted(channels.values(), key=lambda c: c.id):
            s = schemas.get(c.schema_id)
            kind = schema_kind(s.name) if s is not None else None
            if c.id in decoders or kind is None or (c.message_encoding, s.encoding) not in ENCODINGS:
                continue  # side topics this reader cannot decode are left out, not fatal
            if opts.calibration_topic is None and kind in CALIBRATION_KINDS:
                calibration_ids.append(c.id)
            elif not (kind in STATIC_KINDS and c.topic.endswith("tf_static")):
                continue
            decoders[c.id] = ChannelDecoder(path, c, s)

        image_log_times: list[int] = []
        image_stamps: list[int] = []
        keyframes: list[bool] | None = [] if decoders[image_ch.id].kind == "video" else None
        first_key = None
        image_size = None
        image_frame = ""
        poses: list[PoseMessage] = []
        pose_stamps: list[int] = []
        calibrations: dict[int, CalibrationMessage] = {}
        statics: dict[str, TransformMessage] = {}
        topics = [channels[i].topic for i in decoders]
        # file order, not log-time order: without a summary mcap would sort (hold) every message
        messages = _message_reader(f, opts.validate_crc).iter_messages(topics=topics, log_time_order=False)
        for _, channel, message in messages:
            decode = decoders.get(channel.id)
            if decode is None:
                continue
            if channel.id == image_ch.id:
                img = decode(message.data, message.log_time)
                image_log_times.append(message.log_time)
                stamp = img.stamp_ns if opts.timestamp == "header" and img.stamp_ns > 0 else message.log_time
                image_stamps.append(stamp)
                if keyframes is not None:
                    keyframes.append(_video_frame(path, channel.topic, img, message.log_time))
                    if first_key is None and keyframes[-1]:
                        first_key = (img, message.log_time)  # decoded once every frame is known decodable
                elif image_size is None:
                    rgb = decode_image(img, path, channel.topic, message.log_time)
                    image_size, image_frame = (rgb.shape[1], rgb.shape[0]), img.frame_id
            elif channel.id == pose_ch.id:
                msg = decode(message.data, message.log_time)
                for p in msg if isinstance(msg, list) else [msg]:  # a /tf message holds several frames
                    poses.append(p.as_pose() if isinstance(p, TransformMessage) else p)
                    use_log = opts.timestamp == "log" or poses[-1].stamp_ns <= 0
                    pose_stamps.append(message.log_time if use_log else poses[-1].stamp_ns)
            elif channel.id in calibration_ids:
                if channel.id not in calibrations:  # the first is the one used; a camera sends it often
                    calibrations[channel.id] = decode(message.data, message.log_time)
            else:
                msg = decode(message.data, message.log_time)
                for t in msg if isinstance(msg, list) else [msg]:
                    statics.setdefault(t.child, t)
    if not image_log_times:
        raise SkipLog(path.stem, f"no messages on the camera topic {image_ch.topic}")
    if first_key is not None:
        rgb = _first_picture(path, image_ch.topic, *first_key)
        image_size, image_frame = (rgb.shape[1], rgb.shape[0]), first_key[0].frame_id
    if image_size is None:
        raise SkipLog(path.stem, f"no keyframe on the video topic {image_ch.topic}")
    if not poses:
        raise SkipLog(path.stem, f"no messages on the pose topic {pose_ch.topic}")

    pose_kind = decoders[pose_ch.id].kind
    poses, stamp_list, base = _select_base_frame(path, pose_ch.topic, poses, pose_stamps, opts.base_frame)
    frames = sorted({p.frame_id for p in poses})
    if len(frames) > 1:
        raise DawnDataError(path, f"topic {pose_ch.topic}: poses are given in several frames {frames}")
    stamps = np.array(stamp_list, dtype=np.int64)
    order = np.argsort(stamps, kind="stable")
    stamps = stamps[order]
    keep = np.r_[True, np.diff(stamps) > 0]  # a repeated stamp keeps its first pose
    order, stamps = order[keep], stamps[keep]
    xyz = np.array([poses[i].position for i in order], dtype=np.float64).reshape(-1, 3)
    yaw = np.unwrap(quaternion_xyzw_yaw(np.array([poses[i].orientation for i in order], dtype=np.float64)))
    use_twist = pose_kind == "odometry" and opts.velocity != "poses"
    if opts.velocity == "twist" and pose_kind != "odometry":
        raise DawnDataError(path, f"velocity=twist, but topic {pose_ch.topic} ({pose_kind}) carries no twist")
    twist = None
    if use_twist:
        twist = np.array([(*poses[i].linear[:2], poses[i].angular[2]) for i in order], dtype=np.float64)

    calibration = None
    for cid in calibration_ids:
        cal = calibrations.get(cid)
        if cal is not None and (cal.frame_id == image_frame or opts.calibration_topic is not None):
            calibration = cal
            break
    notes = []
    sensor2ego = _static_chain(statics, image_frame, base)
    if calibration is None:
        notes.append("no camera calibration for frame " + repr(image_frame))
    if sensor2ego is None:
        notes.append(f"no static transform from {image_frame!r} to {base!r}")
    return Recording(
        path=path,
        image_channel=image_ch,
        image_decoder=decoders[image_ch.id],
        pose_topic=pose_ch.topic,
        image_log_times=image_log_times,
        image_keyframes=None if keyframes is None else np.array(keyframes, dtype=bool),
        image_stamps=np.array(image_stamps, dtype=np.int64),
        image_size=image_size,
        image_frame=image_frame,
        pose_t=stamps,
        pose_xyz=xyz,
        pose_yaw=yaw,
        pose_twist=twist,
        base_frame=base,
        calibration=calibration,
        sensor2ego=sensor2ego,
        notes=notes,
    )


def _video_frame(path: Path, topic: str, img, log_time: int) -> bool:
    """Whether a CompressedVideo message is a keyframe; DawnDataError for what this reader cannot decode."""
    try:
        info = frame_info(img.format, img.data)
    except VideoError as e:
        raise DawnDataError(path, f"topic {topic}: video frame at log time {log_time} {e}") from None
    if info.b_frame:
        raise DawnDataError(
            path,
            f"topic {topic}: video frame at log time {log_time} is a B-frame; CompressedVideo streams "
            "must have none (each frame decodable from the frames before it)",
        )
    return info.keyframe


def _first_picture(path: Path, topic: str, img, log_time: int):
    try:
        return VideoDecoder().decode(img.data, 0)
    except VideoError as e:
        raise DawnDataError(path, f"topic {topic}: video frame at log time {log_time} {e}") from None


def _select_base_frame(
    path: Path, topic: str, poses: list[PoseMessage], stamps: list[int], wanted: str | None
) -> tuple[list[PoseMessage], list[int], str]:
    """The poses (and their stamps) of one child frame, and that frame's name (the ego's base frame)."""
    children = sorted({p.child_frame_id for p in poses if p.child_frame_id is not None})
    if wanted is None and len(children) > 1:
        if "base_link" not in children:
            raise DawnDataError(
                path, f"topic {topic}: poses of several frames {children}; choose one with -O base_frame=NAME"
            )
        wanted = "base_link"
    if wanted is None:
        return poses, stamps, children[0] if children else "base_link"
    if children and wanted not in children:
        raise DawnDataError(path, f"topic {topic}: no poses of base_frame {wanted!r}; frames: {children}")
    keep = [i for i, p in enumerate(poses) if p.child_frame_id in (wanted, None)]
    return [poses[i] for i in keep], [stamps[i] for i in keep], wanted


def _static_chain(statics: dict[str, TransformMessage], child: str, base: str) -> np.ndarray | None:
    """child -> base from static transforms (each names its parent), or None if the chain breaks."""
    m = np.eye(4)
    frame, seen = child, set()
    while frame != base:
        t = statics.get(frame)
        if t is None or frame in seen:
            return None
        seen.add(frame)
        m = transform_matrix(quaternion_xyzw_to_matrix(t.rotation), t.translation) @ m
        frame = t.parent
    return m


def calibration_matrix(cal: CalibrationMessage, width: int, height: int) -> np.ndarray:
    """K (3, 3) for images of width x height; rescaled where the calibration is for another size."""
    k = np.array(cal.k, dtype=np.float64).reshape(3, 3)
    if cal.width > 0 and cal.height > 0 and (cal.width, cal.height) != (width, height):
        sx, sy = width / cal.width, height / cal.height
        k[0, 0] *= sx
        k[0, 1] *= sx
        k[1, 1] *= sy
        # pixel centres scale as (u + 0.5) * s - 0.5
        k[0, 2] = (k[0, 2] + 0.5) * sx - 0.5
        k[1, 2] = (k[1, 2] + 0.5) * sy - 0.5
    return k


class ImageStream:
    """Sequential access to one topic's images, shared by a log's frame loaders.

    The converter asks for frames in time order, so one forward iterator over the topic (in file
    order, as the first pass read it) serves them all, decompressing each chunk once; asking for
    an earlier image restarts it. A video frame is decoded from the latest keyframe at or before
    it: moving forward the decoder goes on from where it is (or jumps to a later keyframe), going
    back restarts it. The file stays open while loaders are alive and closes with them.
    """

    def __init__(
        self,
        path: Path,
        channel: Channel,
        decoder: ChannelDecoder,
        log_times: list[int],
        validate_crc: bool,
        keyframes: np.ndarray | None = None,
    ) -> None:
        self.path, self.decoder = path, decoder
        self.topic, self.channel_id = channel.topic, channel.id  # a topic may have several channels
        self.log_times = log_times  # (M,) per image message, in file order
        self.validate_crc = validate_crc
        # (M,) ordinal of the latest keyframe at or before each video message, -1 before the first
        self.gop_start = None
        if keyframes is not None:
            marks = np.where(keyframes, np.arange(len(keyframes)), -1)
            self.gop_start = np.maximum.accumulate(marks) if len(marks) else marks
        self._file = None
        self._iter = None
        self._next = 0  # ordinal of the message the iterator yields next
        self._video: VideoDecoder | None = None  # fed every message since its keyframe, up to _next

    def _restart(self) -> None:
        if self._file is None:
            self._file = open(self.path, "rb")
            weakref.finalize(self, self._file.close)
        reader = _message_reader(self._file, self.validate_crc)
        self._iter = reader.iter_messages(topics=[self.topic], log_time_order=False)
        self._next = 0
        self._video = None

    def _step(self):
        """The channel's next message (the (_next - 1)-th after the call)."""
        while True:
            item = next(self._iter, None)
            if item is None or self._next >= len(self.log_times):
                problem = f"image {self._next} is gone; file changed?"
                raise DawnDataError(self.path, f"topic {self.topic}: {problem}")
            if item[1].id != self.channel_id:
                continue
            message = item[2]
            if message.log_time != self.log_times[self._next]:
                raise DawnDataError(self.path, f"topic {self.topic}: recording changed while reading")
            self._next += 1
            return message

    def read(self, ordinal: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of the `ordinal`-th image message of the topic."""
        with _reading(self.path):
            if self.gop_start is not None:
                return self._read_video(ordinal)
            if self._iter is None or ordinal < self._next:
                self._restart()
            while True:
                message = self._step()
                if self._next - 1 == ordinal:
                    img = self.decoder(message.data, message.log_time)
                    return decode_image(img, self.path, self.topic, message.log_time)

    def _read_video(self, ordinal: int) -> np.ndarray:
        key = int(self.gop_start[ordinal])
        if key < 0:
            problem = f"video frame {ordinal} precedes the first keyframe"
            raise DawnDataError(self.path, f"topic {self.topic}: {problem}")
        if self._iter is None or ordinal < self._next or (self._video is None and key < self._next):
            self._restart()
        if key >= self._next:
            self._video = None  # the frames before this keyframe are not needed
        while True:
            message = self._step()
            at = self._next - 1
            if self._video is None:
                if at < key:
                    continue
                self._video = VideoDecoder()
            img = self.decoder(message.data, message.log_time)
            try:
                rgb = self._video.decode(img.data, at)
            except VideoError as e:
                self._iter = self._video = None
                raise DawnDataError(
                    self.path, f"topic {self.topic}: video frame at log time {message.log_time} {e}"
                ) from None
            if at == ordinal:
                return rgb

    def loader(self, ordinal: int, width: int, height: int) -> Callable[[], np.ndarray]:
        def load() -> np.ndarray:
            rgb = self.read(ordinal)
            if rgb.shape[:2] != (height, width):
                raise DawnDataError(
                    self.path,
                    f"topic {self.topic}: image {ordinal} is {rgb.shape[1]}x{rgb.shape[0]}, "
                    f"the first is {width}x{height}",
                )
            return rgb

        return load
