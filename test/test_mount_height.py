"""One model serves any radar mounting height: simulated worlds seen from a radar mounted 0.5 m and
1.0 m above the ground give obstacle grids that agree (each one's occupied cells lie within one
cell of the other's) and height maps within one voxel, through `rolls replay` with the mounting
pose read from each bag's /tf_static. Measured with the bundled model (trained with radar mounts
of 0.4-1.5 m) over the 9 worlds of WORLDS, 4 frames each, pooled: 0.86 of the low mount's
occupied cells lie near the high mount's and 0.91 the other way. 6 of the 9 worlds reach 0.8
both ways. Two urban worlds do not (seed 41: 0.74, seed 45: 0.46 from the low mount): the simulated
radar keeps its 3,000 strongest detections; from the high mount the returns of vehicles within
10 m fill that budget and push out far obstacle returns (with the cap lifted those two reach 0.89 / 0.85
and 0.86 / 0.82). Loop 47 falls just short from the high mount (0.788, the cap not binding; the
model's precision within a cell there is 0.44 from either mount). Heights agree to a median
0.000 m. docs/readme/training.md has the per-mount precision and recall.
The bar here is the target, 0.8 each way, pooled."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import binary_dilation

from rolls_core.checkpoint import load
from rolls_core.cli import main as rolls
from rolls_core.sim import simulate_bag
from simdata import small_config
from test_node_support import bag_messages, grid_array, require_default_model

OCCUPIED = 65


# (scenario, seed): the worlds seen from both mounts (seeds 41-49, no training seed)
WORLDS = (("urban", 41), ("suburb", 42), ("parking", 43), ("industrial", 44), ("urban", 45), ("urban", 46),
          ("loop", 47), ("rural", 48), ("mixed", 49))


def _replay(tmp_path, height: float, scenario: str = "urban", seed: int = 41):
    cfg = small_config(scenario, frames=4, seed=seed, small=True)
    cfg.radar_extrinsic.xyz = (cfg.radar_extrinsic.xyz[0], cfg.radar_extrinsic.xyz[1], height)
    bag = tmp_path / f"{scenario}{seed}_radar_{height:g}"
    simulate_bag(cfg, bag, progress=False)
    out = tmp_path / f"{scenario}{seed}_out_{height:g}"
    assert rolls(["replay", "--bag", str(bag), "--out", str(out), "--extrinsic-from-bag"]) == 0
    grids = [grid_array(m) for _, m in bag_messages(out, "/rolls/occupancy")]
    heights = [np.frombuffer(bytes(m.data), np.float32).reshape(m.height, m.width).T
               for _, m in bag_messages(out, "/rolls/height")]
    return grids, heights


def _near(a: np.ndarray, b: np.ndarray) -> tuple[int, int]:
    """(cells of ``a`` within one cell (8-neighbourhood) of a cell of ``b``, cells of ``a``)."""
    return int((a & binary_dilation(b, np.ones((3, 3), bool))).sum()), int(a.sum())


def test_grids_from_two_mounting_heights_agree(tmp_path):
    require_default_model()
    if not load(None).grid.ground_aligned:
        pytest.skip("the bundled model is a legacy sensor-frame model: trained for one mounting")
    voxel = load(None).grid.voxel_size[2]
    counts, dh = np.zeros((2, 2), np.int64), []  # per direction: [near, cells], pooled over the scans
    for scenario, seed in WORLDS:
        low, low_h = _replay(tmp_path, 0.5, scenario, seed)
        high, high_h = _replay(tmp_path, 1.0, scenario, seed)
        assert len(low) == len(high) > 0
        world = np.zeros((2, 2), np.int64)
        for a, b, ha, hb in zip(low, high, low_h, high_h):
            oa, ob = a >= OCCUPIED, b >= OCCUPIED
            world += [_near(oa, ob), _near(ob, oa)]
            both = (a >= 0) & (b >= 0)
            dh.append(np.median(np.abs(ha - hb)[both]))
        counts += world
        w = world[:, 0] / np.maximum(world[:, 1], 1)
        print(f"{scenario} seed {seed}: 0.5 m -> 1.0 m {w[0]:.3f}, 1.0 m -> 0.5 m {w[1]:.3f} over {world[:, 1]} cells")
    share = counts[:, 0] / np.maximum(counts[:, 1], 1)
    print(f"obstacle agreement over {len(WORLDS)} worlds: 0.5 m -> 1.0 m {share[0]:.3f}, 1.0 m -> 0.5 m "
          f"{share[1]:.3f} over {counts[:, 1].sum()} occupied cells; height median |diff| {np.median(dh):.3f} m")
    assert counts[:, 1].min() > 0
    assert share.min() >= 0.8
    assert np.median(dh) <= voxel
