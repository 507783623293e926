"""Radar sensor presets: which PointCloud2 fields carry power and Doppler, in which unit, and how
they map onto the feature scale the models were trained on.

The models learn from the simulator (``rolls sim``), whose power is an SNR-like dB. A real
radar reports power in its own unit (RCS in dBsm, an SNR in dB, a linear amplitude), so a
preset says how to bring it onto that scale::

    u       = power                 (power_unit db_snr or dbsm)
            = 10 log10(power)       (power_unit linear)
    p_model = power_scale * u + power_offset_db
    doppler_model = doppler_scale * doppler          (m/s, the sign the simulator uses)

Built-ins (:data:`BUILTIN`): ``sim`` (the default), ``ti_iwr6843``, ``conti_ars548``,
``oculii_eagle``, ``zf_frgen21``; or the path of a YAML file with the fields of
:class:`SensorPreset` (``yaml.safe_load``, every key checked). The node (parameter ``sensor``),
``rolls replay --sensor``, ``rolls labels`` and ``rolls eval`` (``data.sensor``) all decode a
radar cloud through one preset: :meth:`SensorPreset.decode` (a PointCloud2) or
:meth:`SensorPreset.to_model` (features a bag reader decoded with :meth:`SensorPreset.aliases`).

The input range (:func:`input_range`) is what ``rolls train`` records about its training
radar (power on the model's scale, points per scan) and what the node compares each cloud
with (:func:`range_warnings`).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .errors import RollsError

POWER_UNITS = ("db_snr", "dbsm", "linear")
# A cloud whose median power (model scale) is further than this from the training median is flagged.
POWER_TOLERANCE_DB = 15.0
# ... and one with fewer than the training median points per scan divided by this.
DENSITY_FACTOR = 5.0
_DEFAULT_POWER_FIELDS = ("power", "Power", "rcs", "RCS", "intensity", "snr", "snr_db")
_DEFAULT_DOPPLER_FIELDS = ("doppler", "Doppler", "velocity", "v", "v_r", "v_doppler_mps")


@dataclass(frozen=True)
class SensorPreset:
    """How one radar's PointCloud2 becomes the model's ``[N, 5]`` x y z power doppler.

    Attributes:
        name: the preset's name (a YAML preset: its file stem unless set).
        power_fields, doppler_fields: PointField names tried in order (first present wins;
            none present: the column is 0).
        power_unit: ``db_snr`` (an SNR-like dB, the simulator's), ``dbsm`` (radar cross
            section) or ``linear`` (converted by 10 log10 first).
        power_offset_db, power_scale: ``p_model = power_scale * u + power_offset_db`` (dB).
        doppler_scale: m/s of the model per unit of the Doppler field (-1 flips the sign).
        power_range: ``(min, max)`` plausible power in the sensor's own unit; points outside
            are dropped and counted (``linear``: min must be > 0).
        elevation_sigma_deg: 1-sigma elevation uncertainty of one detection (degrees).
        azimuth_half_deg: half the horizontal field of view (degrees).
        max_range_m: the sensor's reach in its usual configuration (horizontal, m), or None (the
            model's field of view, :class:`rolls_core.inference.FovConfig`): the node publishes
            unknown past it, and ``rolls eval`` scores inside it (:func:`sensor_fov`).
        doppler_planar: the Doppler ego-velocity is fitted in the radar's xy plane (a radar whose
            elevation is too coarse for a 3D fit; the node's ``temporal.planar`` and ``rolls eval
            --planar`` are then on whatever they say).
        typical_power: ``(p5, p50, p95)`` power per point in the sensor's own unit, measured on
            recordings, or None where not measured.
        typical_points: ``(p5, p50, p95)`` points per scan, or None where not measured.
        max_detections: the most detections the radar reports in one scan (its datasheet's), or
            None where not known. A scan that holds that many is the strongest of more: far, weak
            returns can be missing from it, and the node's /diagnostics says so.
        detection_threshold: the power (the sensor's own unit) at which the radar detects a return
            half the time, or None where not known: the floor a full detection list's reach is
            measured from (:func:`saturated_reach`).
        description: where the numbers come from.
    """

    name: str = ""
    power_fields: tuple[str, ...] = _DEFAULT_POWER_FIELDS
    doppler_fields: tuple[str, ...] = _DEFAULT_DOPPLER_FIELDS
    power_unit: str = "db_snr"
    power_offset_db: float = 0.0
    power_scale: float = 1.0
    doppler_scale: float = 1.0
    power_range: tuple[float, float] = (-100.0, 200.0)
    elevation_sigma_deg: float = 1.5
    azimuth_half_deg: float = 56.0
    max_range_m: float | None = None
    doppler_planar: bool = False
    typical_power: tuple[float, float, float] | None = None
    typical_points: tuple[float, float, float] | None = None
    max_detections: int | None = None
    detection_threshold: float | None = None
    description: str = ""

    def validate(self) -> None:
        """Raises :class:`RollsError` naming the first bad key."""
        if self.power_unit not in POWER_UNITS:
            raise RollsError(f"power_unit must be one of {', '.join(POWER_UNITS)}, got {self.power_unit!r}")
        for key in ("power_fields", "doppler_fields"):
            names = getattr(self, key)
            if any(not n for n in names):
                raise RollsError(f"{key}: field names must be non-empty strings, got {list(names)}")
        numbers = {k: getattr(self, k) for k in ("power_offset_db", "power_scale", "doppler_scale",
                                                 "elevation_sigma_deg", "azimuth_half_deg")}
        for key, v in numbers.items():
            if not np.isfinite(v):
                raise RollsError(f"{key} must be finite, got {v}")
        if not self.power_scale > 0 or self.doppler_scale == 0:
            raise RollsError(f"power_scale must be > 0 and doppler_scale non-zero, got {self.power_scale}, "
                             f"{self.doppler_scale}")
        lo, hi = self.power_range
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise RollsError(f"power_range must be [min, max] with min < max, got {list(self.power_range)}")
        if self.power_unit == "linear" and not lo > 0:
            raise RollsError(f"power_range: a linear power needs min > 0 (10 log10 of it), got {lo}")
        if self.elevation_sigma_deg < 0 or not 0 < self.azimuth_half_deg <= 180:
            raise RollsError(f"elevation_sigma_deg must be >= 0 and azimuth_half_deg in (0, 180], got "
                             f"{self.elevation_sigma_deg}, {self.azimuth_half_deg}")
        if self.max_range_m is not None and not (np.isfinite(self.max_range_m) and self.max_range_m > 0):
            raise RollsError(f"max_range_m must be a positive number (m) or null, got {self.max_range_m}")
        if self.detection_threshold is not None and not np.isfinite(self.detection_threshold):
            raise RollsError(f"detection_threshold must be a finite number or null, got {self.detection_threshold}")
        if self.max_detections is not None and not (isinstance(self.max_detections, int)
                                                    and not isinstance(self.max_detections, bool)
                                                    and self.max_detections > 0):
            raise RollsError(f"max_detections must be a positive whole number or null, got {self.max_detections!r}")
        for key in ("typical_power", "typical_points"):
            v = getattr(self, key)
            if v is not None and not (np.all(np.isfinite(v)) and v[0] <= v[1] <= v[2]):
                raise RollsError(f"{key} must be [p5, p50, p95] in increasing order, got {list(v)}")

    def aliases(self) -> dict[str, tuple[str, ...]]:
        """Field names for ``msg_adapters.pointcloud2_to_features(aliases=...)``."""
        return {"power": tuple(self.power_fields), "doppler": tuple(self.doppler_fields)}

    def limits(self):
        """``msg_adapters.PointLimits`` with this sensor's :attr:`power_range`."""
        from msg_adapters import PointLimits

        return PointLimits(power_range=tuple(float(v) for v in self.power_range))

    def to_model_power(self, power: np.ndarray) -> np.ndarray:
        """Power in the sensor's unit ``[N]`` -> the model's scale (the simulator's dB SNR), float32."""
        p = np.asarray(power, dtype=np.float32)
        if self.power_unit == "linear":
            with np.errstate(divide="ignore", invalid="ignore"):  # decode() never passes <= 0 (power_range)
                p = np.float32(10.0) * np.log10(p)
        return (np.float32(self.power_scale) * p + np.float32(self.power_offset_db)).astype(np.float32, copy=False)

    def to_model(self, features: np.ndarray, missing: Sequence[str] = ()) -> np.ndarray:
        """``[N, 5]`` x y z power doppler in the sensor's units -> ``[M, 5]`` float32 on the
        model's scale: rows outside :meth:`limits` dropped, power and Doppler converted.
        ``missing``: features the cloud lacks (their column of 0 is neither checked nor converted)."""
        f = np.asarray(features, dtype=np.float32)
        return self._convert(f if "power" in missing else f[self.limits().mask(f)], missing)

    def _convert(self, f: np.ndarray, missing: Sequence[str]) -> np.ndarray:
        """Power and Doppler columns of ``f [N, 5]`` (within the limits) onto the model's scale, in place."""
        if "power" not in missing:
            f[:, 3] = self.to_model_power(f[:, 3])
        if self.doppler_scale != 1.0 and "doppler" not in missing:
            f[:, 4] *= np.float32(self.doppler_scale)
        return f

    def decode(self, cloud: Any, aliases: dict[str, Sequence[str]] | None = None):
        """A radar PointCloud2 -> ``msg_adapters.CloudFeatures`` whose ``features [N, 5]``
        (cloud frame) carry power and Doppler on the model's scale (as :meth:`to_model`); rows
        outside :meth:`limits` are counted in ``dropped_out_of_range``, NaN/Inf rows in
        ``dropped_nonfinite``.

        ``aliases`` overrides this preset's field names per key (the node's ``fields.power`` /
        ``fields.doppler``). Raises ``msg_adapters.AdapterError`` for a cloud it cannot read.
        """
        from msg_adapters import pointcloud2_to_features

        table = {**self.aliases(), **{k: tuple(v) for k, v in (aliases or {}).items()}}
        try:
            names = {str(f.name) for f in cloud.fields}
        except (AttributeError, TypeError):
            names = set()  # a malformed cloud: the adapter names the problem below
        # a cloud without a power field has a power column of 0, which a linear power_range would drop
        limits = self.limits() if names & set(table["power"]) else None
        feats = pointcloud2_to_features(cloud, aliases=table, limits=limits)
        feats.features = self._convert(feats.features, feats.missing)  # the adapter applied the limits
        return feats

    def detection_floor_db(self) -> float | None:
        """:attr:`detection_threshold` on the model's scale (dB), or None where not known."""
        if self.detection_threshold is None:
            return None
        return float(self.to_model_power(np.asarray([self.detection_threshold]))[0])

    def typical_range(self) -> dict | None:
        """:func:`input_range`-style record of :attr:`typical_power` (on the model's scale) and
        :attr:`typical_points`, or None where the preset has no measured figures."""
        if self.typical_power is None or self.typical_points is None:
            return None
        return {"power_db": [round(float(v), 2) for v in self.to_model_power(np.asarray(self.typical_power))],
                "points_per_scan": [float(v) for v in self.typical_points]}


BUILTIN: dict[str, SensorPreset] = {p.name: p for p in (
    SensorPreset(
        name="sim", power_unit="db_snr", elevation_sigma_deg=1.5, azimuth_half_deg=56.0,
        typical_power=(8.8, 24.0, 34.9), typical_points=(671, 2286, 2557), max_detections=3000,
        detection_threshold=12.0,
        description="the rolls simulator (rolls sim): power an SNR-like dB; measured on 24 scans of the six "
                    "scenario/weather bags, points inside the default grid (per-scene medians 15 to 31 dB); "
                    "its default radar reports its 3,000 strongest detections and detects half the returns "
                    "of 12 dB (radar.detection_threshold_db)"),
    SensorPreset(
        name="ti_iwr6843", power_fields=("intensity", "snr"), doppler_fields=("velocity", "doppler"),
        power_unit="db_snr", elevation_sigma_deg=10.0, azimuth_half_deg=60.0, max_range_m=25.0, doppler_planar=True,
        typical_power=(6.0, 11.0, 26.0), typical_points=(25, 41, 65),
        description="TI IWR6843 with ti_mmwave_rospkg (intensity in dB); 412 handheld indoor scans: elevation "
                    "spread -30 to +20 deg (coarse elevation resolution), range p95 11 m indoors; 25 m "
                    "outdoors (the simulator's preset; a chirp configuration of your own: max_range_m in a YAML)"),
    SensorPreset(
        name="conti_ars548", power_fields=("RCS", "rcs"), doppler_fields=("v", "v_r", "range_rate"),
        power_unit="dbsm", power_offset_db=28.0, power_range=(-128.0, 127.0), elevation_sigma_deg=1.5,
        azimuth_half_deg=60.0, max_detections=800,
        description="Continental ARS548 with the ars548_ros driver (RCS int8 dBsm, v radial velocity); RCS "
                    "shifted like the ZF FRGen21's (not measured on recordings); at most 800 detections per "
                    "cycle (datasheet)"),
    SensorPreset(
        name="oculii_eagle", power_fields=("snr_db", "Power", "power"), doppler_fields=("doppler", "Doppler"),
        power_unit="db_snr", elevation_sigma_deg=1.5, azimuth_half_deg=60.0,
        description="Oculii Eagle (MSC-RAD4R, NTU4DRadLM): an SNR in dB, taken as is (not measured on "
                    "recordings); 120 x 40 deg field of view"),
    SensorPreset(
        name="zf_frgen21", power_fields=("rcs", "RCS"), doppler_fields=("v_r", "vr", "velocity", "doppler"),
        power_unit="dbsm", power_offset_db=28.0, power_range=(-100.0, 100.0), elevation_sigma_deg=2.0,
        azimuth_half_deg=60.0, typical_power=(-40.0, -12.5, 9.0), typical_points=(242, 300, 352),
        description="ZF FRGen21 as in View-of-Delft (RCS in dBsm, v_r uncompensated); 3 urban scans: RCS median "
                    "-10 to -15 dBsm, +28 dB puts it at 13 to 18 on the simulator's scale"),
)}


def bag_sensor(bag: str | Path) -> str | None:
    """The sensor preset a rosbag2 directory names for its radar (``metadata.yaml``
    ``custom_data`` key ``rolls.sensor``, written by ``rolls simulate --radar``), or None when it
    names none (a bag of the simulator's default radar, or any other recording). A single-file
    bag (``.mcap`` / ``.db3`` without a folder) names none."""
    import yaml

    meta = Path(bag) / "metadata.yaml"
    if not meta.is_file():
        return None
    try:
        info = (yaml.safe_load(meta.read_text()) or {}).get("rosbag2_bagfile_information", {})
    except (OSError, yaml.YAMLError) as exc:
        raise RollsError(f"{meta}: unreadable bag metadata ({exc})") from exc
    name = ((info or {}).get("custom_data") or {}).get("rolls.sensor")
    return str(name) if name else None


def sensor_fov(fov, sensor: SensorPreset):
    """The field of view of a radar of ``sensor`` on a model whose own is ``fov`` (a
    :class:`rolls_core.inference.FovConfig`, the same type back): the preset's azimuth
    (``azimuth_half_deg``) and, where the preset gives one, its reach (``max_range_m``, at most
    ``fov``'s); ``fov``'s minimum range. Outside it the grid is unknown (-1): a 25 m radar does
    not call the road at 40 m free."""
    reach = fov.max_range_m if sensor.max_range_m is None else min(fov.max_range_m, float(sensor.max_range_m))
    out = replace(fov, azimuth_half_deg=float(sensor.azimuth_half_deg), max_range_m=float(reach))
    out.validate()
    return out


def saturated_reach(power: np.ndarray, reported: int, limit: int, floor_db: float | None,
                    reach_m: float) -> float | None:
    """The range (m, from the radar) within which a scan that filled the radar's detection list
    still shows a weak obstacle (one at the sensor's floor at full reach); None when the list was not full (``reported < limit``, or
    ``limit`` 0) or the sensor's floor ``floor_db`` is unknown (None).

    A radar that reports at most ``limit`` detections keeps the strongest. The weakest it kept,
    ``P_min`` (dB, the least of ``power [N]``, the model's scale), is then its detection threshold
    in place of its own, ``floor_db`` (:meth:`SensorPreset.detection_floor_db`). An obstacle whose return reaches that
    floor at ``reach_m`` (the field of view's reach) falls below ``P_min`` beyond
    ``reach_m * 10 ** (-(P_min - floor_db) / 20)``. That is the radar equation of an extended
    target, power ~ r^-2 (the simulator's law); a point target (r^-4) would lose only the square
    root of that factor, so the reach is the shorter, safer one for both.

    Measured in the simulator on an urban world with the radar 1.0 m up, whose 3,000 detections
    were all vehicle returns within 10 m: reaches of 19 to 66 m. The grid then published 0.047 of
    the true obstacle cells free instead of 0.385, and 0.645 of the free cells free instead of
    0.874 (docs/readme/model.md, "A full detection list")."""
    if limit <= 0 or reported < limit or floor_db is None or not len(power):
        return None
    p_min = float(np.min(power))
    if not np.isfinite(p_min):
        return None
    return float(reach_m) * 10.0 ** (-max(p_min - float(floor_db), 0.0) / 20.0)


def load_sensor(name_or_yaml_path: str) -> SensorPreset:
    """The built-in preset of that name, or the preset in that YAML file (validated; errors
    name the file and the key). Raises :class:`RollsError`."""
    key = str(name_or_yaml_path).strip()
    if key in BUILTIN:
        return BUILTIN[key]
    path = Path(key).expanduser()
    if not key or not path.is_file():
        raise RollsError(f"sensor {key!r}: neither a built-in preset ({', '.join(BUILTIN)}) nor a YAML file")
    stat = path.stat()
    return _load_yaml_preset(str(path.resolve()), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=16)
def _load_yaml_preset(path: str, mtime_ns: int, size: int) -> SensorPreset:
    """One YAML preset, cached until the file changes (``mtime_ns``, ``size`` key the cache)."""
    from .config import from_dict, load_yaml

    preset = from_dict(SensorPreset, load_yaml(path), path)
    return preset if preset.name else replace(preset, name=Path(path).stem)


def input_range(power: np.ndarray, points_per_scan: np.ndarray) -> dict:
    """The record of a radar input's range: ``{"power_db": [p5, p50, p95], "points_per_scan":
    [p5, p50, p95], "scans": n}`` from every point's power on the model's scale ``[P]`` and the
    point count of each scan ``[n]`` (plain floats, for a checkpoint)."""
    power = np.asarray(power, dtype=np.float64)
    counts = np.asarray(points_per_scan, dtype=np.float64)
    if power.size == 0 or counts.size == 0:
        raise RollsError(f"input range: needs points and scans, got {power.size} points in {counts.size} scans")
    return {"power_db": [round(float(v), 2) for v in np.percentile(power, [5, 50, 95])],
            "points_per_scan": [round(float(v), 1) for v in np.percentile(counts, [5, 50, 95])],
            "scans": int(counts.size)}


def reference_range(recorded: dict | None) -> tuple[dict, str]:
    """``(range, what it is)``: a checkpoint's recorded input range, else the ``sim`` preset's
    typical range (the simulator the bundled models were trained on)."""
    if recorded:
        return recorded, "the model's training data"
    return BUILTIN["sim"].typical_range(), "the simulator's typical range (the checkpoint records none)"


def range_warnings(power: np.ndarray, n_points: int, reference: dict, reference_name: str,
                   sensor: str) -> dict[str, str]:
    """Why a cloud lies far outside the ``reference`` range (:func:`input_range`), per kind:
    ``power`` (median power ``[N]``, model scale, more than :data:`POWER_TOLERANCE_DB` off the
    reference median) and ``density`` (fewer than the reference median points per scan divided
    by :data:`DENSITY_FACTOR`). Empty when the cloud fits."""
    out = {}
    fix = (f"sensor preset is {sensor!r}; set the sensor parameter (node `sensor`, `rolls replay --sensor`, "
           f"`data.sensor`) to your radar's: {', '.join(BUILTIN)} or a preset YAML")
    ref_power, ref_points = float(reference["power_db"][1]), float(reference["points_per_scan"][1])
    if len(power):
        median = float(np.median(power))
        if abs(median - ref_power) > POWER_TOLERANCE_DB:
            out["power"] = (f"radar power median {median:.1f} dB on the model's scale is {median - ref_power:+.1f} dB "
                            f"off the {ref_power:.1f} dB of {reference_name}; {fix}")
    if n_points < ref_points / DENSITY_FACTOR:
        out["density"] = (f"radar cloud has {n_points} points, fewer than 1/{DENSITY_FACTOR:g} of the "
                          f"{ref_points:.0f} per scan of {reference_name}: the model may fall back on its "
                          f"prior; {fix}")
    return out
