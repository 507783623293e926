"""rolls: all-weather occupancy from 4D radar (ament_python package ``rolls_ros``).

The distribution carries three Python packages: ``rolls_core`` (no ROS), ``msg_adapters``
(ROS messages <-> numpy) and ``rolls_ros`` (the rclpy node). On a ROS 2 Jazzy install it
builds with ``colcon build``; in this project's ``.venv`` it is installed editable by
``make setup``.
"""
from glob import glob

from setuptools import find_packages, setup

package_name = "rolls_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=["rolls_core", "rolls_core.*", "msg_adapters",
                                    "msg_adapters.*", "rolls_ros", "rolls_ros.*"]),
    package_data={"rolls_core": ["weights/*.pt", "weights/*.md", "weights/*.json"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/params", glob("params/*.yaml") + glob("params/*.rviz")),
    ],
    install_requires=["setuptools", "numpy", "pyyaml"],
    extras_require={
        # Training, evaluation and bag tools; the node itself needs only torch + numpy + yaml.
        "train": ["torch==2.13.0", "rosbags", "scipy", "tqdm", "matplotlib"],
        # Simulator-only dependencies (ray casting); never needed by the node.
        "sim": ["rosbags", "scipy", "tqdm", "matplotlib"],
        # The onnxruntime inference backend and `rolls export --onnx`; the node runs without it.
        "onnx": ["onnxruntime==1.32.0", "onnx==1.23.2"],
    },
    zip_safe=True,
    maintainer="rolls developers",
    maintainer_email="rolls@example.com",
    description="All-weather occupancy from 4D radar, learned with LiDAR supervision (4D-ROLLS).",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "occupancy_node = rolls_ros.occupancy_node:main",
            "rolls = rolls_core.cli:main",
        ],
        # commands and benchmark suites of the ROS layer, found by the core without naming it
        "rolls.commands": ["replay = rolls_ros.replay"],
        "rolls.bench_suites": ["node = rolls_ros.bench", "node_bev_seg = rolls_ros.bench_bev_seg",
                               "node_temporal = rolls_ros.bench_temporal", "node_precision = rolls_ros.bench_precision"],
    },
)
