"""rolls_core: everything of rolls that is not ROS (numpy + torch only; never imports rclpy)."""
import os as _os

# OpenMP threads that busy-wait between parallel regions steal the core from each other (and
# from the node's executor) on a small loaded CPU: measured p50 390-460 ms with the default
# policy vs 35-60 ms with PASSIVE for the Predictor at load 8 on 2 cores. Read once when torch
# is imported, so it is set here, before any rolls module imports torch; a user's value wins.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
