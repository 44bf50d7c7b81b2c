"""ROS message types of the run log: the typestore (with can_msgs registered) and the topic table.

The log is written with ROS 2 Humble definitions (the distribution a Raspberry Pi running
Ubuntu 22.04 ships). ``can_msgs/msg/Frame`` is not part of rosbags' stores, so it is
registered here from its ROS 2 definition (ros-drivers/ros_canopen, ``can_msgs``).
"""

from __future__ import annotations

from functools import lru_cache

CAN_FRAME_MSG = """\
std_msgs/Header header
uint32 id
bool is_rtr
bool is_extended
bool is_error
uint8 dlc
uint8[8] data
"""

# topic-map key (pipeodo.core.config.TopicMap field) -> ROS 2 message type, DESIGN.md's table
TOPIC_TYPES: dict[str, str] = {
    "imu": "sensor_msgs/msg/Imu",
    "camera_visual": "sensor_msgs/msg/CompressedImage",
    "camera_profile": "sensor_msgs/msg/CompressedImage",
    "camera_info": "sensor_msgs/msg/CameraInfo",
    "lidar": "sensor_msgs/msg/PointCloud2",
    "can": "can_msgs/msg/Frame",
    "gps": "sensor_msgs/msg/NavSatFix",
    "tf_static": "tf2_msgs/msg/TFMessage",
    "robot": "std_msgs/msg/String",
    "ground_truth": "geometry_msgs/msg/PoseStamped",
    "odometry": "nav_msgs/msg/Odometry",
    "wheel_odometry": "nav_msgs/msg/Odometry",
}

STRING_TYPE = "std_msgs/msg/String"

# topic-map keys whose topic may carry another type as well (the converter reads each); the first is
# the one pipeodo writes (TOPIC_TYPES)
ACCEPTED_TYPES: dict[str, tuple[str, ...]] = {
    "wheel_odometry": ("nav_msgs/msg/Odometry", "geometry_msgs/msg/TwistWithCovarianceStamped"),
}


def accepted_types(key: str) -> tuple[str, ...]:
    """The ROS 2 message types a topic-map key reads (``TOPIC_TYPES[key]`` first)."""
    return ACCEPTED_TYPES.get(key, (TOPIC_TYPES[key],))

# TF frame ids written by pipeodo (the defaults of robot.topics.frames, pipeodo.core.config.FrameNames)
FRAME_WORLD = "world"
FRAME_BODY = "base_link"
FRAME_IMU = "imu_link"
FRAME_CAMERA = "camera"
FRAME_LIDAR = "lidar"
FRAME_GPS = "gps"
FRAME_WHEEL_ODOMETRY = "wheel_odom"  # child frame of the simulated wheel odometry when frames.wheel_odometry = ""


def normalize_msgtype(msgtype: str) -> str:
    """'sensor_msgs/Imu' (ROS 1 style) -> 'sensor_msgs/msg/Imu'; ROS 2 names unchanged."""
    parts = msgtype.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return msgtype


@lru_cache(maxsize=1)
def typestore():
    """The ROS 2 Humble typestore with ``can_msgs/msg/Frame`` registered (built once)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(CAN_FRAME_MSG, "can_msgs/msg/Frame"))
    return store
