"""Small simulated bags for tests: ``make_sim_bag(tmp_path, ...) -> Path`` (docs/contracts.md).

``small=True`` shrinks the LiDAR to 32 beams x 256 azimuth steps (same field of view and
models) so a 4-frame bag takes about a second. Bags are simulated once per set of arguments
in a pytest session and copied into each caller's ``tmp_path``, so tests may modify them.
"""
from __future__ import annotations

import atexit
import shutil
import tempfile
from pathlib import Path

from rolls_core.sim import LidarConfig, SimConfig, simulate_bag

_CACHE: dict[tuple, Path] = {}
_CACHE_DIR: Path | None = None


def small_config(scenario: str = "urban", weather: str = "clear", frames: int = 4, seed: int = 0,
                 small: bool = True) -> SimConfig:
    """The :class:`SimConfig` that :func:`make_sim_bag` simulates."""
    lidar = LidarConfig(beams=32, azimuth_steps=256) if small else LidarConfig()
    return SimConfig(scenario=scenario, weather=weather, frames=frames, seed=seed, lidar=lidar)


def make_sim_bag(tmp_path: Path, scenario: str = "urban", weather: str = "clear", frames: int = 4, seed: int = 0,
                 small: bool = True, storage: str = "mcap") -> Path:
    """A rosbag2 directory in ``tmp_path`` with the simulator's topics (DESIGN.md section 4)."""
    global _CACHE_DIR
    key = (scenario, weather, frames, seed, small, storage)
    if key not in _CACHE:
        if _CACHE_DIR is None:
            _CACHE_DIR = Path(tempfile.mkdtemp(prefix="rolls-simbags-"))
            atexit.register(shutil.rmtree, _CACHE_DIR, True)
        out = _CACHE_DIR / f"{scenario}_{weather}_{frames}_{seed}_{'small' if small else 'full'}_{storage}"
        simulate_bag(small_config(scenario, weather, frames, seed, small), out, storage=storage, progress=False)
        _CACHE[key] = out
    dest = Path(tmp_path) / _CACHE[key].name
    if not dest.exists():
        shutil.copytree(_CACHE[key], dest)
    return dest
