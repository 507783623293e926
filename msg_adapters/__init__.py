"""msg_adapters: the one place where ROS messages meet numpy.

Works the same with rclpy message objects and rosbags message objects: decoders duck-type
on field names, builders take the message classes of one flavour
(:func:`rclpy_classes`, :func:`rosbags_classes`). Depends on numpy only.
"""
from .errors import AdapterError
from .grid_msgs import (
    IMAGE_ENCODINGS,
    OccupancyGridArray,
    image_to_numpy,
    numpy_to_image,
    numpy_to_occupancy_grid,
    occupancy_grid_to_numpy,
)
from .message_classes import (
    DiagnosticClasses,
    MessageClasses,
    rclpy_classes,
    rclpy_diagnostic_classes,
    rosbags_classes,
    rosbags_diagnostic_classes,
)
from .pointcloud2 import (
    DATATYPES,
    DEFAULT_ALIASES,
    DEFAULT_LIMITS,
    FEATURE_NAMES,
    MAX_POINT_BYTES,
    CloudFeatures,
    PointLimits,
    as_byte_buffer,
    fill_uint8,
    numpy_to_pointcloud2,
    pointcloud2_dtype,
    pointcloud2_to_features,
    read_points,
    resolve_feature_fields,
    structured_to_fields,
)

__all__ = [
    "AdapterError", "DATATYPES", "DEFAULT_ALIASES", "DEFAULT_LIMITS", "FEATURE_NAMES", "IMAGE_ENCODINGS",
    "MAX_POINT_BYTES", "CloudFeatures", "DiagnosticClasses", "MessageClasses", "OccupancyGridArray", "PointLimits",
    "as_byte_buffer", "fill_uint8", "image_to_numpy", "numpy_to_image", "numpy_to_occupancy_grid",
    "numpy_to_pointcloud2", "occupancy_grid_to_numpy", "pointcloud2_dtype", "pointcloud2_to_features",
    "rclpy_classes", "rclpy_diagnostic_classes", "read_points", "resolve_feature_fields", "rosbags_classes",
    "rosbags_diagnostic_classes", "structured_to_fields",
]
