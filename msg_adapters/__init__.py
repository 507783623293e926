"""msg_adapters: the one place where ROS messages meet numpy.

Works the same with rclpy message objects and rosbags message objects (duck typing on
fields). Depends on numpy only.
"""
from .errors import AdapterError
from .pointcloud2 import (
    DATATYPES,
    DEFAULT_ALIASES,
    FEATURE_NAMES,
    CloudFeatures,
    numpy_to_pointcloud2,
    pointcloud2_dtype,
    pointcloud2_to_features,
    read_points,
    structured_to_fields,
)

__all__ = [
    "AdapterError", "DATATYPES", "DEFAULT_ALIASES", "FEATURE_NAMES", "CloudFeatures",
    "numpy_to_pointcloud2", "pointcloud2_dtype", "pointcloud2_to_features", "read_points",
    "structured_to_fields",
]
