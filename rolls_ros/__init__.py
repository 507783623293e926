"""rolls_ros: the rclpy node and live replay. Thin: parsing, threading, publishing."""
