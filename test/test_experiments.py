"""``rolls_core.experiments``: bags simulated once and reused, label caches (strict or not), run
folders named by their resolved training config; and the held-out voxel IoU of
``scripts/score_default.py`` on grids small enough to count by hand."""
import math

import numpy as np
import pytest

from rolls_core.errors import RollsError
from rolls_core.experiments import ensure_bag, ensure_cache, run_dir_for, steps_done
from script_loader import REPO, load_script

SMALL = {"lidar": {"beams": 32, "azimuth_steps": 256}}
FAST_LABELS = ["grid.x_range=[0,12.8]", "grid.y_range=[-6.4,6.4]", "grid.voxel_size=0.4", "queries.num_queries=256"]


def test_bag_is_simulated_once_then_reused(tmp_path):
    logs = []
    bag = ensure_bag(("urban", "clear", 3), tmp_path / "bags", 2, SMALL, log=logs.append)
    assert bag == tmp_path / "bags" / "urban_clear_3" and (bag / "metadata.yaml").is_file()
    stamps = {p: p.stat().st_mtime_ns for p in bag.iterdir()}
    again = ensure_bag(("urban", "clear", 3), tmp_path / "bags", 2, SMALL, log=logs.append)
    assert again == bag and {p: p.stat().st_mtime_ns for p in bag.iterdir()} == stamps
    assert len(logs) == 1 and "simulating" in logs[0]
    # by name alone the settings are not checked; hashed names keep other settings apart
    hashed = ensure_bag(("urban", "clear", 3), tmp_path / "bags", 2, SMALL, prefix="train_", hashed=True,
                        log=logs.append)
    assert hashed.name.startswith("train_urban_clear_3-") and len(hashed.name.rsplit("-", 1)[1]) == 8
    other = ensure_bag(("urban", "clear", 3), tmp_path / "bags", 3, SMALL, prefix="train_", hashed=True,
                       log=logs.append)
    assert other != hashed and len(logs) == 3


def test_cache_skips_a_broken_bag_unless_strict(tmp_path):
    good = ensure_bag(("urban", "clear", 0), tmp_path, 2, SMALL, log=lambda m: None)
    bad = ensure_bag(("loop", "clear", 0), tmp_path, 2, SMALL, log=lambda m: None)
    (mcap,) = bad.glob("*.mcap")
    mcap.write_bytes(mcap.read_bytes()[:64])  # cut before the first message: nothing to recover
    with pytest.raises(RollsError, match="1 bag.*loop_clear_0"):
        ensure_cache([good, bad], tmp_path / "strict", FAST_LABELS, strict=True)
    out = ensure_cache([good, bad], tmp_path / "lenient", FAST_LABELS)
    from rolls_core.data.dataset import RollsDataset

    assert out == tmp_path / "lenient" and len(RollsDataset(out)) > 0


def test_run_dir_names_the_resolved_config(tmp_path):
    config = REPO / "params" / "train_bev_seg.yaml"
    ov = ["seed=0", "init_from=null"]
    run = run_dir_for(tmp_path, "x", config, ov)
    assert run.parent == tmp_path / "runs" and run.name.startswith("x-") and len(run.name) == len("x-") + 10
    assert run_dir_for(tmp_path, "x", config, list(ov)) == run  # same config, same run
    assert run_dir_for(tmp_path, "x", config, [*ov, "seed=1"]) != run
    assert run_dir_for(tmp_path, "x", config, [*ov, "objective_options.head.feature_norm=true"]) != run
    assert run_dir_for(tmp_path, "x", config, [*ov, "max_steps=7"]) == run  # a budget change resumes
    assert run_dir_for(tmp_path, "x", config, ov, parents=[]) != run  # what else it depends on counts
    assert run_dir_for(tmp_path, "x", config, ov, parents=[("abc", 2)]) != run_dir_for(
        tmp_path, "x", config, ov, parents=[("abc", 3)])
    assert steps_done(run) == -1  # nothing trained there yet


@pytest.mark.filterwarnings("ignore:Mean of empty slice")
def test_score_default_voxel_iou_by_hand():
    score = load_script("score_default")
    # 1 x 1 x 4 grids; the last voxel is outside the mask in both frames
    gt = [np.array([[[1, 0, 2, 1]]]), np.array([[[0, 0, 0, 0]]])]
    mask = np.array([[[True, True, True, False]]])
    occ = [np.array([[[0.9, 0.6, 0.1, 0.9]]]), np.array([[[0.2, 0.7, 0.0, 0.0]]])]
    val = score.voxel_iou_figures([(gt[0], mask, {"m": occ[0]}), (gt[1], mask, {"m": occ[1]})])
    # frame 0: predicted {0, 1}, truth {0, 2}: 1 / 3; frame 1: predicted {1}, truth {}: 0 / 1
    assert val["val_voxel_iou_frame_mean_m"] == pytest.approx((1 / 3 + 0) / 2)
    assert val["val_voxel_iou_m"] == pytest.approx(1 / 4)  # pooled: (1 + 0) / (3 + 1)
    empty = score.voxel_iou_figures([(gt[1], mask, {"m": np.zeros((1, 1, 4))})])
    assert math.isnan(empty["val_voxel_iou_m"]) and math.isnan(empty["val_voxel_iou_frame_mean_m"])


def test_score_default_voxel_iou_matches_the_count_over_random_frames():
    score = load_script("score_default")
    rng = np.random.default_rng(0)
    frames = [(rng.integers(0, 3, (6, 5, 4)) * (rng.random((6, 5, 4)) < 0.3),
               np.broadcast_to(rng.random((6, 5))[:, :, None] < 0.7, (6, 5, 4)),
               {"a": rng.random((6, 5, 4)), "b": rng.random((6, 5, 4)) ** 3}) for _ in range(5)]
    val = score.voxel_iou_figures(frames)
    for name in ("a", "b"):
        inter = union = 0
        ious = []
        for gt, mask, preds in frames:
            p, g = (preds[name] >= 0.5) & mask, (gt > 0) & mask
            a, b = np.count_nonzero(p & g), np.count_nonzero(p | g)
            inter, union = inter + a, union + b
            ious.append(a / b)
        assert val[f"val_voxel_iou_{name}"] == pytest.approx(inter / union, abs=1e-15)
        assert val[f"val_voxel_iou_frame_mean_{name}"] == pytest.approx(np.mean(ious), abs=1e-15)
