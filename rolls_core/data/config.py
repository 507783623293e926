"""Configuration of ``rolls labels``: topics (with dataset presets), pairing, extrinsics, cache.

YAML layout (every key optional)::

    data:    {preset: msc_rad4r, sensor: oculii_eagle, lidar_topic: /os_cloud_node/points, pair_tolerance: 0.05,
              radar_to_lidar: [x, y, z, roll, pitch, yaw], base_to_lidar: [x, y, z, roll, pitch, yaw],
              lidar_label_field: label,
              label_table: semantic_kitti, label_rays: 16384, label_free_margin: 0.4, odom_topic: /odom}
    grid:    {x_range: [0, 51.2], y_range: [-25.6, 25.6], z_range: [-0.4, 5.6], voxel_size: 0.4,
              frame_id: base_footprint, ground_aligned: true}
    queries: {num_queries: 8192, occupied_fraction: 0.5, near_empty_fraction: 0.25, surface_offset: 0.1}
    cache:   {shard_frames: 64, lidar_max_points: 120000, lidar_dtype: float16, seed: 0}
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path

from ..errors import RollsError
from ..grid import GridSpec
from ..labels import QueryConfig

# Topic / frame defaults per dataset. The LiDAR topics and all frame names of the public
# datasets are our best guess from their drivers' defaults (Ouster ``os_cloud_node``, Livox
# ``livox_ros_driver`` with PointCloud2 output); set them in the YAML when a bag differs.
# A cloud's non-empty ``header.frame_id`` always wins over the preset's frame name.
PRESETS: dict[str, dict[str, str | None]] = {
    "simulator": {"radar_topic": "/radar/points", "lidar_topic": "/lidar/points",
                  "radar_frame": "radar", "lidar_frame": "lidar", "gt_topic": "/eval/occupancy_gt",
                  "label_table": "rolls", "sensor": "sim"},  # the simulator's LiDAR label field holds rolls class ids
    "msc_rad4r": {"radar_topic": "/oculii_radar/point_cloud", "lidar_topic": "/os_cloud_node/points",
                  "radar_frame": "oculii_radar", "lidar_frame": "os_sensor", "gt_topic": None,
                  "label_table": "semantic_kitti", "sensor": "oculii_eagle"},
    "ntu4dradlm": {"radar_topic": "/radar_enhanced_pcl", "lidar_topic": "/livox/lidar",
                   "radar_frame": "radar", "lidar_frame": "livox_frame", "gt_topic": None,
                   "label_table": "semantic_kitti", "sensor": "oculii_eagle"},
}


@dataclass
class BagDataConfig:
    """Where the scans are in a bag and how radar meets LiDAR.

    Attributes:
        preset: ``simulator`` (default), ``msc_rad4r`` or ``ntu4dradlm``; fills the fields left None.
        radar_topic, lidar_topic: sensor_msgs/PointCloud2 topics.
        radar_frame, lidar_frame: frame names used when a cloud's header has none.
        gt_topic: simulator ground truth (voxel centres x y z label); None or missing -> no GT
            from it (then the LiDAR labels give it, when the cloud has them).
        lidar_label_field: per-point semantic label field of the LiDAR cloud (default ``label``;
            None: not read). Where the bag has no usable ``gt_topic``, it gives ``occ_gt`` /
            ``bev_labels`` with unobserved voxels marked unknown (docs/readme/data.md).
        label_table: raw label id -> rolls class: ``semantic_kitti`` (uint32, semantic id in the
            lower 16 bits), ``rolls`` (ids already rolls classes 0..6, the simulator's LiDAR) or
            the path of a YAML mapping ``{raw_id: class}``. Default from the preset.
        label_rays: at most this many LiDAR rays per frame mark the voxels they pass as observed free.
        label_free_margin: the last metres of each ray before its return are not marked free.
        pair_tolerance: max |radar stamp - LiDAR stamp| in seconds for a pair (default 50 ms).
        radar_to_lidar: ``[x, y, z, roll, pitch, yaw]`` (m, rad): the radar's pose in the LiDAR
            frame, used when the bag's ``/tf_static`` cannot connect the two frames.
        extrinsic_source: ``auto`` (tf_static, else config), ``tf_static`` or ``config``.
        base_to_lidar: ``[x, y, z, roll, pitch, yaw]`` (m, rad): the LiDAR's pose in the ground-aligned
            grid frame (``grid.frame_id``). When set it is used as is; else the bag's ``/tf_static``
            gives it, else a ground-plane fit of the LiDAR (:mod:`.ground`). Unused by a legacy
            (``ground_aligned: false``) grid, which is the LiDAR frame itself.
        sensor: the radar's sensor preset (:func:`rolls_core.sensors.load_sensor`: ``sim``,
            ``ti_iwr6843``, ``conti_ars548``, ``oculii_eagle``, ``zf_frgen21`` or a preset YAML):
            its power / Doppler fields and their mapping onto the model's scale. Default from the
            preset (``simulator``: sim; ``msc_rad4r``, ``ntu4dradlm``: oculii_eagle).
        odom_topic: nav_msgs/Odometry topic whose pose, interpolated at each radar stamp, the cache
            stores (``odom_pose``, ``odom_twist``) for multi-scan training; null, or a bag without
            it, stores NaN.
    """

    preset: str = "simulator"
    radar_topic: str | None = None
    lidar_topic: str | None = None
    radar_frame: str | None = None
    lidar_frame: str | None = None
    gt_topic: str | None = None
    pair_tolerance: float = 0.05
    radar_to_lidar: list[float] | None = None
    extrinsic_source: str = "auto"
    base_to_lidar: list[float] | None = None
    lidar_label_field: str | None = "label"
    label_table: str | None = None
    label_rays: int = 16384
    label_free_margin: float = 0.4
    sensor: str | None = None
    odom_topic: str | None = "/odom"

    def __post_init__(self) -> None:
        # a sensor the user named wins; otherwise a bag that names its own (bag_sensor) does
        self._sensor_given = self.sensor is not None
        if self.preset not in PRESETS:
            raise RollsError(f"data.preset must be one of {sorted(PRESETS)}, got {self.preset!r}")
        for key, value in PRESETS[self.preset].items():
            if getattr(self, key) is None:
                setattr(self, key, value)

    def validate(self) -> None:
        if not self.radar_topic or not self.lidar_topic:
            raise RollsError("data: radar_topic and lidar_topic must be set")
        if not self.pair_tolerance > 0:
            raise RollsError(f"data.pair_tolerance must be > 0 s, got {self.pair_tolerance}")
        if self.radar_to_lidar is not None and len(self.radar_to_lidar) != 6:
            raise RollsError(f"data.radar_to_lidar must be [x, y, z, roll, pitch, yaw], got {self.radar_to_lidar}")
        if self.base_to_lidar is not None and len(self.base_to_lidar) != 6:
            raise RollsError(f"data.base_to_lidar must be [x, y, z, roll, pitch, yaw], got {self.base_to_lidar}")
        if self.extrinsic_source not in ("auto", "tf_static", "config"):
            raise RollsError(f"data.extrinsic_source must be auto, tf_static or config, got {self.extrinsic_source!r}")
        if self.extrinsic_source == "config" and self.radar_to_lidar is None:
            raise RollsError("data.extrinsic_source is 'config' but data.radar_to_lidar is not set")
        if self.lidar_label_field is not None and not self.lidar_label_field:
            raise RollsError("data.lidar_label_field must be a field name or null (not read)")
        if self.label_rays < 1 or not self.label_free_margin >= 0:
            raise RollsError(f"data.label_rays must be >= 1 and data.label_free_margin >= 0 m, got "
                             f"{self.label_rays}, {self.label_free_margin}")
        self.label_lut()  # a bad table fails here, naming its file, not mid-bag
        self.radar_sensor()  # and a bad sensor preset likewise

    def radar_sensor(self, bag=None):
        """The :class:`rolls_core.sensors.SensorPreset` that decodes the radar (``RollsError`` if
        none): ``sensor`` when it was set; otherwise the one ``bag`` names in its metadata
        (:func:`rolls_core.sensors.bag_sensor`, e.g. a ``rolls simulate --radar`` bag), else the
        topic preset's."""
        from ..sensors import bag_sensor, load_sensor

        named = bag_sensor(bag) if bag is not None and not getattr(self, "_sensor_given", True) else None
        return load_sensor(named or self.sensor)

    def label_lut(self):
        """``[65536]`` uint8 raw id -> rolls class of ``label_table`` (:func:`..labels.semantic.table_lut`)."""
        from ..labels.semantic import TABLES, table_lut

        spec = self.label_table or "semantic_kitti"
        if spec not in TABLES and not Path(spec).is_file():
            raise RollsError(f"data.label_table: {spec!r} is neither {' nor '.join(TABLES)} nor a YAML file")
        return table_lut(spec)


@dataclass
class CacheConfig:
    """How the cache is written.

    Attributes:
        shard_frames: frames per shard (one shard never mixes bags).
        lidar_max_points: LiDAR points kept per frame for the teacher input (random subsample
            above it; 0 keeps all). Queries and height maps always use every point.
        lidar_dtype: ``float16`` (half the disk; ~3 cm steps at 50 m, intensity clipped at
            65504) or ``float32``.
        seed: seed of the query sampling and the subsampling (per frame: seed, bag, index).
    """

    shard_frames: int = 64
    lidar_max_points: int = 120000
    lidar_dtype: str = "float16"
    seed: int = 0

    def validate(self) -> None:
        if self.shard_frames < 1:
            raise RollsError(f"cache.shard_frames must be >= 1, got {self.shard_frames}")
        if self.lidar_max_points < 0:
            raise RollsError(f"cache.lidar_max_points must be >= 0, got {self.lidar_max_points}")
        if self.lidar_dtype not in ("float16", "float32"):
            raise RollsError(f"cache.lidar_dtype must be float16 or float32, got {self.lidar_dtype!r}")


@dataclass
class LabelsConfig:
    """Everything ``rolls labels`` depends on; its hash keys the cache."""

    data: BagDataConfig = field(default_factory=BagDataConfig)
    grid: GridSpec = field(default_factory=GridSpec)
    queries: QueryConfig = field(default_factory=QueryConfig)
    cache: CacheConfig = field(default_factory=CacheConfig)

    def validate(self) -> None:
        for f in fields(self):
            sub = getattr(self, f.name)
            if hasattr(sub, "validate"):
                try:
                    sub.validate()
                except RollsError as exc:
                    raise RollsError(f"{f.name}: {exc}") from exc
