"""``rolls eval`` with a downstream checkpoint: per-class IoU / mIoU against the simulated bag's
ground truth, counted over exactly the cells the ground truth scores."""
import json

import numpy as np
import torch

from rolls_core import checkpoint
from rolls_core.cli import main
from rolls_core.config import from_dict
from rolls_core.data import LabelsConfig
from rolls_core.data.bags import iter_paired_scans
from rolls_core.labels.frame import occupancy_gt
from rolls_core.grid import GridSpec
from rolls_core.model import ModelConfig
from rolls_core.model.downstream import build_net
from simdata import make_sim_bag

GRID = GridSpec.from_dict({"x_range": [0, 12.8], "y_range": [-6.4, 6.4], "z_range": [-3, 3], "voxel_size": 0.4})
SMALL = ModelConfig(point_channels=(8,), pool_groups=(2, 2, 2), plane_channels=8, backbone_channels=(8, 16),
                    tpv_channels=8, occ_hidden=(16,))


def test_eval_scores_downstream_heads(tmp_path, capsys):
    bag = make_sim_bag(tmp_path, frames=2)
    torch.manual_seed(0)
    net = build_net(SMALL, GRID, {"bev_seg": {"unet_channels": [8], "bev_stride": 2},
                                  "occ_pred": {"unet_channels": [8]}}).eval()
    ckpt = checkpoint.save(tmp_path / "seg.pt", net, stage="bev_seg")
    out = tmp_path / "report"
    assert main(["eval", "--quiet", "--no-figures", "--checkpoint", f"seg={ckpt}", "--bag", str(bag),
                 "--out", str(out)]) == 0
    res = json.loads((out / "metrics.json").read_text())
    down = res["downstream"]["seg"]
    # the scored cells: every frame's ground truth without 255 (occupied but unlabeled)
    cfg = from_dict(LabelsConfig, {"grid": GRID.to_dict()})
    occ_cells = bev_cells = frames = 0
    for scan in iter_paired_scans(bag, cfg):
        occ, bev = occupancy_gt(scan.gt, GRID)
        occ_cells += int((occ != 255).sum())
        bev_cells += int((bev != 255).sum())
        frames += 1
    assert down["bev_seg"]["frames"] == down["occ_pred"]["frames"] == frames == 2
    assert int(np.sum(down["bev_seg"]["confusion"])) == bev_cells
    assert int(np.sum(down["occ_pred"]["confusion"])) == occ_cells
    # the ground truth holds ground and at least one object class: rows of the confusion matrix
    truth = np.asarray(down["bev_seg"]["confusion"]).sum(1)
    assert truth[1] > 0 and truth[2:].sum() > 0
    for task in ("bev_seg", "occ_pred"):
        assert down[task]["miou"] is None or 0.0 <= down[task]["miou"] <= 1.0
    assert 0.0 <= down["occ_pred"]["geometry_iou"] <= 1.0
    report = (out / "report.md").read_text()
    assert "## Downstream tasks" in report and "| seg | bev_seg | 2 |" in report
    assert "rolls eval: seg: bev_seg mIoU" in capsys.readouterr().out
