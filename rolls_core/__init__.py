"""rolls_core: everything of rolls that is not ROS (numpy + torch only; never imports rclpy)."""
__version__ = "0.1.0"
