"""Checkpoints: round trip, atomic save, and one clear RollsError for every kind of bad file."""
import pickle

import numpy as np
import pytest
import torch

from rolls_core import checkpoint
from rolls_core.cli import main as rolls_main
from rolls_core.errors import RollsError
from rolls_core.grid import GridSpec
from rolls_core.model import ModelConfig, RollsNet

GRID = GridSpec(x_range=(0.0, 4.8), y_range=(-2.4, 2.4), z_range=(-1.2, 1.2), voxel_size=0.4)  # 12 x 12 x 6
CFG = ModelConfig(point_channels=(8, 8), plane_channels=8, backbone_channels=(8, 8), tpv_channels=8, occ_hidden=(8,))


class Foreign:  # an arbitrary object: weights_only loading must refuse to unpickle it
    pass


@pytest.fixture
def net():
    torch.manual_seed(0)
    return RollsNet(CFG, GRID).eval()


def test_round_trip_keeps_weights_and_metadata(net, tmp_path):
    path = checkpoint.save(tmp_path / "sub" / "m.pt", net, stage="stage1",
                           training={"bags": ["urban_clear.mcap"], "frames": 40}, metrics={"val_iou": 0.61},
                           extra={"optimizer": {"step": torch.tensor(3)}})
    assert [p.name for p in path.parent.iterdir()] == ["m.pt"]  # no temp file left behind
    ckpt = checkpoint.load(path, expected_grid=GRID)
    assert ckpt.grid == GRID and ckpt.model_config == CFG and ckpt.format_version == checkpoint.FORMAT_VERSION
    assert ckpt.feature_order == ("x", "y", "z", "power", "doppler")
    assert ckpt.training["frames"] == 40 and ckpt.metrics["val_iou"] == 0.61
    assert ckpt.extra["optimizer"]["step"].item() == 3
    model = ckpt.build_model()
    pts = torch.tensor([[1.0, 0.5, 0.1, 12.0, -1.0], [3.3, -1.1, 0.7, 3.0, 0.5]])
    q = torch.tensor([[[1.0, 0.5, 0.1], [2.0, 0.0, -0.5]]])
    with torch.no_grad():
        a = net(pts, torch.zeros(2, dtype=torch.int64), 1, q)["occ_logits"]
        b = model(pts, torch.zeros(2, dtype=torch.int64), 1, q)["occ_logits"]
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    # the id is a hash of the weights: the same weights give the same id, other weights another
    again = checkpoint.load(checkpoint.save(tmp_path / "again.pt", net))
    assert again.model_id == ckpt.model_id and ckpt.model_id.startswith("stage1-")
    with torch.no_grad():
        net.occ_head.first.bias.add_(1.0)
    assert checkpoint.load(checkpoint.save(tmp_path / "other.pt", net)).model_id != ckpt.model_id


def test_save_refuses_non_plain_metadata(net, tmp_path):
    with pytest.raises(RollsError, match=r"training\.split\.frames .*numpy"):
        checkpoint.save(tmp_path / "m.pt", net, training={"split": {"frames": np.arange(3)}})
    assert not list(tmp_path.iterdir())


def test_missing_file(tmp_path):
    with pytest.raises(RollsError, match="checkpoint not found"):
        checkpoint.load(tmp_path / "nope.pt")


def test_missing_default_model_says_so(tmp_path, monkeypatch):
    monkeypatch.setattr(checkpoint, "DEFAULT_CHECKPOINT", tmp_path / "default.pt")
    with pytest.raises(RollsError, match="no bundled default model.*default.pt"):
        checkpoint.load(None)


def test_truncated_and_garbage_files(net, tmp_path):
    good = checkpoint.save(tmp_path / "good.pt", net).read_bytes()
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(good[: len(good) // 2])
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x00not a checkpoint at all" * 10)
    for p in (trunc, garbage):
        with pytest.raises(RollsError, match="not a readable checkpoint"):
            checkpoint.load(p)


def test_foreign_files(net, tmp_path):
    plain = tmp_path / "state_dict.pt"
    torch.save(net.state_dict(), plain)
    with pytest.raises(RollsError, match="not a rolls checkpoint .*plain state_dict"):
        checkpoint.load(plain)
    obj = tmp_path / "object.pt"
    torch.save({"format": "rolls-checkpoint", "thing": Foreign()}, obj)
    with pytest.raises(RollsError, match="refusing to load.*Foreign"):
        checkpoint.load(obj)
    pick = tmp_path / "pickle.pkl"
    pick.write_bytes(pickle.dumps([1, 2, 3]))
    with pytest.raises(RollsError):
        checkpoint.load(pick)


def _rewrite(path, **changes):
    payload = torch.load(path, weights_only=True)
    payload.update(changes)
    torch.save(payload, path)


def test_incompatible_version_grid_and_weights(net, tmp_path):
    p = checkpoint.save(tmp_path / "v.pt", net)
    _rewrite(p, format_version=99)
    with pytest.raises(RollsError, match="format version 99 is not supported"):
        checkpoint.load(p)
    p = checkpoint.save(tmp_path / "g.pt", net)
    other = GridSpec(x_range=(0.0, 6.4), y_range=(-2.4, 2.4), z_range=(-1.2, 1.2), voxel_size=0.4)
    with pytest.raises(RollsError, match=r"trained for grid .*\(shape \(12, 12, 6\)\) but grid .*\(shape \(16, 12, 6\)\) is configured"):
        checkpoint.load(p, expected_grid=other)
    # a model config that no longer matches the weights still loads as data ...
    _rewrite(p, model_config={**checkpoint.load(p).summary()["model_config"], "tpv_channels": 16})
    # ... but building the model names the mismatch
    with pytest.raises(RollsError, match="weights do not fit the model config"):
        checkpoint.load(p).build_model()
    p = checkpoint.save(tmp_path / "f.pt", net)
    _rewrite(p, feature_order=["x", "y", "z", "rcs", "v"])
    with pytest.raises(RollsError, match="feature order"):
        checkpoint.load(p)


def test_rolls_info_prints_the_model_card(net, tmp_path, capsys):
    p = checkpoint.save(tmp_path / "m.pt", net, training={"bags": ["urban_fog.mcap"]}, metrics={"val_iou": 0.5})
    assert rolls_main(["info", str(p)]) == 0
    out = capsys.readouterr().out
    model_id = checkpoint.load(p).model_id
    assert f"# Model card: {model_id}" in out
    assert "12 x 12 x 6 (864 voxels)" in out and "urban_fog.mcap" in out and "| val_iou | 0.5 |" in out
    assert checkpoint.model_card_markdown(checkpoint.load(p)) == out
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"junk")
    assert rolls_main(["info", str(bad)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("rolls info: error:") and "bad.pt" in err and "\n" not in err


def test_checkpoint_without_ground_aligned_loads_as_the_legacy_frame(net, tmp_path, capsys):
    p = checkpoint.save(tmp_path / "m.pt", net)
    ckpt = checkpoint.load(p)
    assert ckpt.grid.ground_aligned and ckpt.grid.frame_id == "base_footprint"
    assert "- frame: base_footprint (ground-aligned: z = 0 on the ground)" in checkpoint.model_card_markdown(ckpt)
    old = {k: v for k, v in GRID.to_dict().items() if k != "ground_aligned"} | {"frame_id": "lidar"}
    _rewrite(p, grid=old)  # a record written before grids knew the ground
    legacy = checkpoint.load(p)
    assert not legacy.grid.ground_aligned and legacy.grid.frame_id == "lidar" and legacy.grid.shape == (12, 12, 6)
    assert rolls_main(["info", str(p)]) == 0
    assert "- frame: lidar (legacy sensor frame" in capsys.readouterr().out
    assert rolls_main(["info", "--json", str(p)]) == 0
    assert '"ground_aligned": false' in capsys.readouterr().out
