"""The occupancy node's parameters, declared in one place.

:data:`PARAMS` is the single table of every parameter: name, default, type, description,
range or choices, and whether it may change while the node runs. The live node declares
ROS parameters (with descriptors) from it; ``rolls replay --params`` reads the same YAML file
(``params/occupancy_node.yaml``, ROS ``--params-file`` format) and validates it against the
same table, so the node and offline replay cannot drift apart. No rclpy here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rolls_core.errors import RollsError
from rolls_core.frames import DEFAULT_RADAR_MOUNT, GROUND_ESTIMATES, OCCLUSIONS

NODE_NAME = "occupancy_node"
DEVICES = ("cpu", "cuda", "auto")


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: ``kind`` is ``str | int | float | bool | float3`` (3 doubles) or
    ``float3_or_empty`` (3 doubles, or ``[]`` for not set)."""

    name: str
    default: Any
    kind: str
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()
    runtime: bool = True  # False: read-only once the node runs (changing it needs a restart)

    def constraint_text(self) -> str:
        if self.choices:
            return "one of " + ", ".join(self.choices)
        if self.low is not None:
            return f"{self.low:g} <= value <= {self.high:g}" + (" (each of 3)" if self.kind.startswith("float3") else "")
        return ""


PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("autostart", True, "bool", "configure and activate at start (the lifecycle transitions); false: stay "
              "unconfigured until a lifecycle manager drives the node", runtime=False),
    ParamSpec("input_topic", "/radar/points", "str", "radar sensor_msgs/PointCloud2 topic (sensor-data QoS)",
              runtime=False),
    ParamSpec("radar_frame", "", "str",
              "frame_id the radar clouds must carry (the extrinsic maps this frame); empty accepts any frame "
              "(the first cloud's frame is logged)"),
    ParamSpec("sensor", "sim", "str",
              "radar sensor preset: sim, ti_iwr6843, conti_ars548, oculii_eagle, zf_frgen21 or a preset YAML "
              "file; its power/Doppler fields, unit and mapping onto the model's power scale, its field of view "
              "and reach", runtime=False),
    ParamSpec("fov.max_range", 0.0, "float", "metres: the radar's reach in your configuration, /rolls/occupancy is -1 "
              "past it; 0 = the sensor preset's (ti_iwr6843: 25 m), else the model's (80 m)", low=0.0, high=1000.0,
              runtime=False),
    ParamSpec("fov.azimuth_half", 0.0, "float", "degrees: half the radar's horizontal field of view, -1 outside it; "
              "0 = the sensor preset's (sim 56, the others 60)", low=0.0, high=180.0, runtime=False),
    ParamSpec("checkpoint", "", "str", "model checkpoint (.pt); empty = the bundled default model",
              runtime=False),
    ParamSpec("backend", "torch", "str",
              "inference backend: torch, or onnxruntime (the onnx extra; the network is exported into "
              "~/.cache/rolls/onnx on first use, docs/readme/export.md)", choices=("torch", "onnxruntime"),
              runtime=False),
    ParamSpec("precision", "fp32", "str",
              "plane backbones in fp32, or bf16 (about 3x faster where the CPU has AMX / AVX512-BF16, "
              "slower elsewhere), or auto (bf16 where the CPU has those units); docs/readme/node.md",
              choices=("fp32", "bf16", "auto"), runtime=False),
    ParamSpec("device", "cpu", "str", "inference device", choices=DEVICES, runtime=False),
    ParamSpec("threads", 1, "int", "torch intra-op threads for inference (1 was fastest and steadiest on a "
              "shared 2-core machine)", low=1, high=64, runtime=False),
    ParamSpec("radar_to_grid.xyz", list(DEFAULT_RADAR_MOUNT[0]), "float3",
              "radar mounting position in the robot's ground-aligned base frame (base_footprint: x forward, "
              "z = 0 on the ground), metres (x y z): the URDF's numbers; default the simulator's rig",
              low=-100.0, high=100.0),
    ParamSpec("radar_to_grid.rpy", list(DEFAULT_RADAR_MOUNT[1]), "float3",
              "radar mounting orientation in the base frame, radians (roll pitch yaw, R = Rz Ry Rx)",
              low=-math.pi, high=math.pi),
    ParamSpec("legacy.grid_in_base.xyz", [], "float3_or_empty",
              "legacy sensor-frame models only, when the checkpoint does not record it: position of the model's "
              "grid frame (its training LiDAR) in the base frame, metres; [] = not set", low=-100.0, high=100.0,
              runtime=False),
    ParamSpec("legacy.grid_in_base.rpy", [], "float3_or_empty",
              "legacy models only: orientation of the model's grid frame in the base frame, radians (roll pitch "
              "yaw); [] = not set", low=-math.pi, high=math.pi, runtime=False),
    ParamSpec("fields.power", "", "str",
              "comma-separated PointField names tried for radar power; empty = the sensor preset's"),
    ParamSpec("fields.doppler", "", "str",
              "comma-separated PointField names tried for Doppler velocity; empty = the sensor preset's"),
    ParamSpec("max_points", 100000, "int", "clouds with more points are rejected (counted, not processed)",
              low=1, high=10_000_000),
    ParamSpec("detection_limit", -1, "int", "the most detections the radar reports per scan (its datasheet's): a "
              "cloud that holds that many kept the strongest, so /diagnostics warns when most do and "
              "obstacle.saturated_reach cuts the free space; -1 = the sensor preset's max_detections, 0 = none",
              low=-1, high=10_000_000),
    ParamSpec("publish.height", True, "bool", "publish /rolls/height (sensor_msgs/Image 32FC1)"),
    ParamSpec("height.source", "occupancy", "str", "what /rolls/height comes from: occupancy = the centre of each "
              "column's highest voxel with p >= 0.5 (the ground where none is); head = the model's height head",
              choices=("occupancy", "head"), runtime=False),
    ParamSpec("publish.occupancy_3d", True, "bool", "publish /rolls/occupancy_3d (occupied voxel centres)"),
    ParamSpec("publish.dynamic", True, "bool", "publish /rolls/dynamic (moving detections, PointCloud2 x y z v_r_comp "
              "power) and /rolls/dynamic/grid (OccupancyGrid of the cells with motion)"),
    ParamSpec("temporal.k", 0, "int", "radar scans per model input: the last k, motion-compensated into the current "
              "scan's frame (1 = the current scan alone, the input unchanged; 0 = the k the checkpoint was "
              "trained for, `rolls info`)", low=0, high=8, runtime=False),
    ParamSpec("temporal.max_age", 0.5, "float", "seconds: the oldest scan used, before the current one",
              low=0.0, high=5.0, runtime=False),
    ParamSpec("temporal.planar", False, "bool", "fit the Doppler ego-velocity in the radar's xy plane (radars with a "
              "coarse elevation); on by itself where the sensor preset says doppler_planar (ti_iwr6843)",
              runtime=False),
    ParamSpec("odom_topic", "", "str", "nav_msgs/Odometry topic for the ego motion (reliable, depth 50); empty = no "
              "subscription: the ego velocity comes from the radar's Doppler", runtime=False),
    ParamSpec("dynamic.threshold", 0.5, "float", "m/s: a point whose ego-compensated radial velocity exceeds this "
              "(and 3 sigma of the Doppler noise) is moving", low=0.0, high=50.0, runtime=False),
    ParamSpec("occupancy_3d.threshold", 0.65, "float", "probability at or above which a voxel goes to "
              "/rolls/occupancy_3d (0.65: Nav2's occupied_thresh)", low=0.0, high=1.0),
    ParamSpec("occupancy_3d.max_points", 20000, "int", "most voxels per /rolls/occupancy_3d message: the most "
              "probable are kept, the rest counted (occupancy_3d_voxels_cut)", low=1, high=10_000_000),
    ParamSpec("obstacle.ground_estimate", "auto", "str", "the obstacle band's ground: off = the mounting ground "
              "(z = 0 of a ground-aligned grid), on = this frame's estimate when within "
              "obstacle.max_ground_deviation of it; terrain = a per-column ground that follows the terrain "
              "(rising at most obstacle.terrain_slope per metre); auto = off for a ground-aligned grid, on for a "
              "legacy one", choices=GROUND_ESTIMATES, runtime=False),
    ParamSpec("obstacle.terrain_slope", 0.2, "float", "rise per metre the terrain-following ground may take, from "
              "the radar and from column to column (obstacle.ground_estimate: terrain)", low=0.0, high=1.0,
              runtime=False),
    ParamSpec("obstacle.max_ground_deviation", 0.4, "float", "metres: a per-frame ground estimate further than "
              "this from the mounting ground is ignored (the mounting ground is used)", low=0.0, high=10.0,
              runtime=False),
    ParamSpec("obstacle.return_floor", 65, "int", "least /rolls/occupancy value of a visible cell holding a radar "
              "return at obstacle height (25 or more: never free to Nav2)", low=25, high=100, runtime=False),
    ParamSpec("obstacle.occlusion", "unknown", "str", "a /rolls/occupancy cell that would be free but lies behind a "
              "published obstacle, seen from the radar: unknown = -1 (the radar did not see it), off = the model's "
              "value", choices=OCCLUSIONS, runtime=False),
    ParamSpec("obstacle.occlusion_keep_free", 8, "int", "a shadowed cell the model publishes below this stays free "
              "(obstacle.occlusion: unknown; 0 = every shadowed free cell is unknown)", low=0, high=25, runtime=False),
    ParamSpec("obstacle.saturated_reach", False, "bool", "a cloud that holds detection_limit points: a cell that "
              "would be free beyond the reach of a weak obstacle at its weakest kept power is -1 (the radar "
              "dropped weaker returns; a safety-first trade, docs/readme/model.md)", runtime=False),
    ParamSpec("diagnostics_period", 1.0, "float", "seconds between /diagnostics messages", low=0.1, high=60.0,
              runtime=False),
    ParamSpec("diagnostics.window", 5.0, "float", "seconds of recent input the /diagnostics level judges "
              "(drop rate, rejections, p99 latency, input rate)", low=0.5, high=600.0),
    ParamSpec("diagnostics.max_drop_rate", 0.2, "float", "WARN when more than this share of the window's clouds "
              "was dropped (the newest cloud wins while inference is busy)", low=0.0, high=1.0),
    ParamSpec("diagnostics.latency_budget_ms", 100.0, "float", "WARN when the window's p99 latency (arrival to "
              "published grid) exceeds this, ms", low=1.0, high=60000.0),
    ParamSpec("diagnostics.expected_rate_hz", 0.0, "float", "the radar's rate: WARN when the window's input rate "
              "falls below it by more than diagnostics.rate_tolerance; 0 = not checked", low=0.0, high=1000.0),
    ParamSpec("diagnostics.rate_tolerance", 0.1, "float", "allowed shortfall of the input rate, a share of "
              "diagnostics.expected_rate_hz", low=0.0, high=1.0),
    ParamSpec("diagnostics.timeout", 3.0, "float", "ERROR when no radar cloud has arrived for this many seconds "
              "(since the start too)", low=0.1, high=3600.0),
)
SPECS: dict[str, ParamSpec] = {p.name: p for p in PARAMS}


def check_value(spec: ParamSpec, value: Any) -> Any:
    """``value`` converted to the spec's type; raises :class:`RollsError` with the reason."""
    where = f"parameter {spec.name!r}"
    if spec.kind == "bool":
        if not isinstance(value, bool):
            raise RollsError(f"{where}: expected true/false, got {value!r}")
        return value
    if spec.kind == "str":
        if not isinstance(value, str):
            raise RollsError(f"{where}: expected a string, got {value!r}")
        if spec.choices and value not in spec.choices:
            raise RollsError(f"{where}: {value!r} is not {spec.constraint_text()}")
        return value
    if spec.kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise RollsError(f"{where}: expected an integer, got {value!r}")
        values = [value]
    elif spec.kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise RollsError(f"{where}: expected a number, got {value!r}")
        value = float(value)
        values = [value]
    elif spec.kind == "float3_or_empty" and isinstance(value, (list, tuple)) and len(value) == 0:
        return []
    elif spec.kind in ("float3", "float3_or_empty"):
        try:
            values = [float(v) for v in value]
        except (TypeError, ValueError):
            raise RollsError(f"{where}: expected 3 numbers, got {value!r}") from None
        if len(values) != 3 or any(isinstance(v, bool) for v in value):
            raise RollsError(f"{where}: expected 3 numbers, got {list(value)!r}")
        value = values
    else:  # pragma: no cover - the table above is the only source of kinds
        raise AssertionError(spec.kind)
    for v in values:
        if not math.isfinite(v):
            raise RollsError(f"{where}: {v!r} is not finite")
        if spec.low is not None and not (spec.low <= v <= spec.high):
            raise RollsError(f"{where}: {v:g} is outside {spec.constraint_text()}")
    return value


def _aliases(text: str) -> tuple[str, ...]:
    return tuple(s.strip() for s in text.split(",") if s.strip())


@dataclass(frozen=True)
class NodeConfig:
    """Validated parameter values (see :data:`PARAMS` for meanings and units)."""

    values: dict = field(default_factory=lambda: {p.name: p.default for p in PARAMS})

    def __getitem__(self, name: str) -> Any:
        return self.values[name]

    @classmethod
    def from_values(cls, values: dict, where: str = "parameters") -> "NodeConfig":
        """Defaults updated with ``values`` (flat dotted names), every value checked."""
        unknown = sorted(set(values) - set(SPECS))
        if unknown:
            raise RollsError(f"{where}: unknown parameter(s) {unknown}; known: {sorted(SPECS)}")
        merged = {p.name: p.default for p in PARAMS}
        for name, v in values.items():
            try:
                merged[name] = check_value(SPECS[name], v)
            except RollsError as exc:
                raise RollsError(f"{where}: {exc}") from None
        return cls(merged)

    def replace(self, changes: dict, running: bool = False) -> "NodeConfig":
        """A new config with ``changes``; with ``running`` read-only parameters are refused."""
        if running:
            frozen = sorted(n for n in changes if n in SPECS and not SPECS[n].runtime)
            if frozen:
                raise RollsError(f"parameter {frozen[0]!r} cannot change while the node runs; restart the node")
        return NodeConfig.from_values({**self.values, **changes})

    # ---- typed views used by the pipeline --------------------------------------------------
    @property
    def extrinsic(self) -> tuple[list[float], list[float]]:
        """``(xyz metres, rpy radians)``: the radar's mounting pose in the base frame."""
        return list(self.values["radar_to_grid.xyz"]), list(self.values["radar_to_grid.rpy"])

    @property
    def grid_in_base(self) -> dict | None:
        """``{"xyz", "rpy"}`` of the ``legacy.grid_in_base.*`` parameters (the Predictor's
        ``grid_in_base``), None when both are empty; one set without the other is an error."""
        xyz, rpy = self.values["legacy.grid_in_base.xyz"], self.values["legacy.grid_in_base.rpy"]
        if not xyz and not rpy:
            return None
        if not xyz or not rpy:
            raise RollsError("parameters 'legacy.grid_in_base.xyz' and 'legacy.grid_in_base.rpy': set both or neither")
        return {"xyz": list(xyz), "rpy": list(rpy)}

    @property
    def obstacle(self) -> dict:
        """``rolls_core.inference.ObstacleConfig`` fields set by the ``obstacle.*`` parameters."""
        return {"ground_estimate": self.values["obstacle.ground_estimate"],
                "max_ground_deviation_m": self.values["obstacle.max_ground_deviation"],
                "terrain_slope": self.values["obstacle.terrain_slope"],
                "return_floor": self.values["obstacle.return_floor"],
                "occlusion": self.values["obstacle.occlusion"],
                "occlusion_keep_free": self.values["obstacle.occlusion_keep_free"],
                "saturated_reach": self.values["obstacle.saturated_reach"]}

    @property
    def temporal(self) -> dict:
        """:class:`rolls_core.temporal.TemporalInput` keyword arguments of the ``temporal.*`` and
        ``dynamic.threshold`` parameters."""
        v = self.values
        return {"k": v["temporal.k"], "max_age_s": v["temporal.max_age"], "planar": v["temporal.planar"],
                "moving_threshold": v["dynamic.threshold"]}

    @property
    def aliases(self) -> dict[str, tuple[str, ...]]:
        """Field names overriding the sensor preset's (only the non-empty ``fields.*`` parameters)."""
        out = {}
        for feat in ("power", "doppler"):
            names = _aliases(self.values[f"fields.{feat}"])
            if names:
                out[feat] = names
        return out


def load_params_file(path: str | Path, node_name: str = NODE_NAME) -> NodeConfig:
    """Read a ROS 2 ``--params-file`` YAML (``<node>: ros__parameters: {...}``, ``/**`` also
    matches) into a :class:`NodeConfig`. Nested mappings flatten to dotted names."""
    from rolls_core.config import load_yaml

    data = load_yaml(path)
    params: dict = {}
    for key in ("/**", node_name, "/" + node_name):
        section = data.get(key)
        if section is None:
            continue
        if not isinstance(section, dict) or not isinstance(section.get("ros__parameters", {}), dict):
            raise RollsError(f"{path}: {key!r} must hold a 'ros__parameters' mapping")
        params.update(_flatten(section.get("ros__parameters", {})))
    if not params and data:
        raise RollsError(f"{path}: no '{node_name}: ros__parameters:' section (top-level keys: {sorted(data)})")
    return NodeConfig.from_values(params, where=str(path))


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, name + "."))
        else:
            out[name] = v
    return out


def default_params_file() -> Path | None:
    """``params/occupancy_node.yaml`` of the source tree or the installed share directory."""
    here = Path(__file__).resolve().parents[1] / "params" / "occupancy_node.yaml"
    if here.is_file():
        return here
    try:
        from ament_index_python.packages import get_package_share_directory

        share = Path(get_package_share_directory("rolls_ros")) / "params" / "occupancy_node.yaml"
        return share if share.is_file() else None
    except Exception:  # noqa: BLE001 - no ament index (plain venv): there is no installed copy
        return None
