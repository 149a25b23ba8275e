"""MCAP recordings: one `.mcap` file per log, anywhere under the root.

Message encodings read: JSON with jsonschema schemas (Foxglove messages) and CDR with ros2msg
definitions (ROS 2, decoded by mcap-ros2-support). Topics:

- camera: `image_topic`, default the first topic (by channel id) whose schema is a
  CompressedImage (foxglove.CompressedImage, sensor_msgs/msg/CompressedImage); one frame per
  image message.
- ego pose: `pose_topic`, default the first foxglove.PoseInFrame, geometry_msgs/msg/PoseStamped,
  geometry_msgs/msg/PoseWithCovarianceStamped or nav_msgs/msg/Odometry topic, else the first
  foxglove.FrameTransform topic that is not a static-transform topic (`*tf_static`). Transform
  topics may carry several child frames: `base_frame` picks one (default: the only one, or
  base_link).
- calibration: `calibration_topic`, default the first foxglove.CameraCalibration /
  sensor_msgs/msg/CameraInfo topic whose frame_id is the image's; K comes from its first message.
  Without one the intrinsics are unknown (NaN), never guessed.
- extrinsics: the static transforms (`*tf_static` topics: foxglove.FrameTransform(s),
  tf2_msgs/msg/TFMessage) chained from the image's frame up to the base frame; NaN where the
  chain does not reach it. ROS optical frames (x right, y down, z forward) are the unified
  camera axes, so the chained transform is `sensor2ego` as it stands.

A frame's time is the image's header stamp (`timestamp=log` uses the MCAP log time instead; a
zero stamp falls back to the log time). The ego state at that time uses no message stamped after
it (`ego`): the latest pose at or before the image, dead-reckoned to its stamp. Velocities come
from the Odometry twist where the pose topic has one (`velocity=twist`; `velocity=poses` ignores
it): linear x/y of the child (base) frame and angular z. Otherwise they are causal derivatives of
the poses at the stream's own rate, rotated into the ego frame. Accelerations are the causal
d/dt of the ego-frame velocity plus the rotation term (a = dv/dt + omega x v), so that they are
the ego-frame components of the global acceleration. Images without a recent pose before them are
dropped; the count is in the log's description. Agents, driving command and caption: None.

Package layout: `options` (the reader's options), `messages` (decoding each message encoding
into normalised records), `recording` (the first pass over a file, topics, transforms, the lazy
image stream), `ego` (the ego state at each image) and `source` (the Source itself).

Memory: the first pass decodes every camera and pose message but keeps only stamps and poses
(plus the first image, for its size). Pixels are read again lazily: the frames share one
sequential reader over the camera topic, in file order, which holds at most the messages of the
chunk being read (mcap decompresses one chunk at a time). Recordings without a summary section
(no chunk index) are streamed the same way, with the same CRC checks.

Bad input: a truncated file, a CRC mismatch or undecodable chunk, an unknown message or schema
encoding on a chosen topic, a malformed message, or a topic option naming no topic of the
recording raise DawnDataError naming the file (and topic); a recording with no messages, or with
no image that has a pose before it, is skipped (SkipLog).

Options (strings from the command line are parsed): image_topic, pose_topic, calibration_topic,
base_frame, validate_crc (default true: chunk CRCs are checked on every read), timestamp
(header | log), velocity (auto | twist | poses), camera (unified camera name, CAM_FRONT), split
(train).
"""

from __future__ import annotations

from dawn_data.sources.mcap.ego import MAX_POSE_AGE_S, frames_of, pose_dynamics
from dawn_data.sources.mcap.messages import (
    CalibrationMessage,
    ChannelDecoder,
    ImageMessage,
    PoseMessage,
    TransformMessage,
    decode_image,
    schema_kind,
)
from dawn_data.sources.mcap.options import McapOptions
from dawn_data.sources.mcap.recording import ImageStream, Recording, calibration_matrix, scan_recording
from dawn_data.sources.mcap.source import McapSource, log_id_for

__all__ = [
    "MAX_POSE_AGE_S",
    "CalibrationMessage",
    "ChannelDecoder",
    "ImageMessage",
    "ImageStream",
    "McapOptions",
    "McapSource",
    "PoseMessage",
    "Recording",
    "TransformMessage",
    "calibration_matrix",
    "decode_image",
    "frames_of",
    "log_id_for",
    "pose_dynamics",
    "scan_recording",
    "schema_kind",
]
