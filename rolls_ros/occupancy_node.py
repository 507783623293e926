"""Placeholder entry point for ``ros2 run rolls_ros occupancy_node``.

The real node arrives with the Predictor and the default model; until then this executable
says so and exits non-zero rather than pretending to work.
"""
import sys


def main(args=None) -> int:
    print("rolls occupancy_node: no occupancy model is installed yet (the node is not built); exiting",
          file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
