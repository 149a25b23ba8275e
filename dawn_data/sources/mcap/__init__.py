"""MCAP recordings: one `.mcap` file per log, anywhere under the root.

Message encodings read, each through its official decoder package: Foxglove messages as JSON with
jsonschema schemas, or as protobuf with FileDescriptorSet schemas (mcap-protobuf-support, as the
Foxglove SDK writes them); ROS 2 as CDR with ros2msg definitions (mcap-ros2-support; the three
pose types' fixed layouts are unpacked directly, `cdr_poses`); ROS 1 with
ros1msg definitions (mcap-ros1-support, as `mcap convert` leaves a rosbag). ROS type names are
matched with and without `/msg/`. Topics:

- camera: `image_topic`, default the first topic (by channel id) whose schema is a
  CompressedImage (foxglove.CompressedImage, sensor_msgs/CompressedImage: JPEG, PNG or WebP),
  else the first foxglove.CompressedVideo (H.264, decoded with PyAV); one frame per message.
  A video frame is decoded from the latest keyframe (an IDR picture with its SPS and PPS) at or
  before it, feeding the messages in order, one picture out per message: nothing after it is
  read. Frames before the first keyframe are dropped (counted in the description); B-frames
  (which the schema forbids) and other codecs are refused.
- ego pose: `pose_topic`, default the first foxglove.PoseInFrame, geometry_msgs/PoseStamped,
  geometry_msgs/PoseWithCovarianceStamped or nav_msgs/Odometry topic, else the first
  foxglove.FrameTransform, foxglove.FrameTransforms or tf2_msgs/TFMessage topic that is not a
  static-transform topic (`*tf_static`), such as /tf. Transform topics may carry several child
  frames: `base_frame` picks one (default: the only one, or base_link); its poses are those in its
  parent frame (for /tf's map -> odom -> base_link: base_link in odom; transforms are not chained).
- calibration: `calibration_topic`, default the first foxglove.CameraCalibration /
  sensor_msgs/CameraInfo topic whose frame_id is the image's; K comes from its first message.
  Without one the intrinsics are unknown (NaN), never guessed.
- extrinsics: the static transforms (`*tf_static` topics: foxglove.FrameTransform(s),
  tf2_msgs/TFMessage) chained from the image's frame up to the base frame; NaN where the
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
into normalised records), `cdr_poses` (ROS 2 pose messages read straight from their bytes, checked
against the official decoder on each channel's first message), `video` (H.264 keyframes and
decoding), `recording` (the first pass over a file, topics, transforms, the lazy image stream),
`ego` (the ego state at each image) and `source` (the Source itself).

Memory: the first pass decodes every camera and pose message but keeps only stamps and poses
(plus the first image, or first keyframe, for its size). Pixels are read again lazily: the frames share one
sequential reader over the camera topic, in file order, which holds at most the messages of the
chunk being read (mcap decompresses one chunk at a time). Recordings without a summary section
(no chunk index) are streamed the same way, with the same CRC checks.

Bad input: a truncated file, a CRC mismatch or undecodable chunk, an unknown message or schema
encoding on a chosen topic, a message definition that does not parse, a malformed message (a
missing field, a payload the decoder refuses, a damaged or unsupported video frame), or a topic
option naming no topic of the recording raise DawnDataError naming the file (and topic); a
recording with no messages, with no image that has a pose before it, or a video without a
keyframe, is skipped (SkipLog).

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
