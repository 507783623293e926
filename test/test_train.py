"""The training loop on a real label cache and the real RollsNet: overfitting, resume, logs, errors.

The cache is built with the real ``rolls labels`` code (``build_cache`` + ``label_frame``) from
synthetic scans: a wall ahead of the LiDAR on flat ground, radar points on the wall.
"""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from rolls_core import checkpoint
from rolls_core.config import from_dict
from rolls_core.data import LabelsConfig, build_cache
from rolls_core.data.cache import BagFrames
from rolls_core.labels.frame import frame_rng, label_frame
from rolls_core.errors import RollsError
from rolls_core.train import load_train_config, train
from rolls_core.train.loop import lr_at

REPO = Path(__file__).resolve().parents[1]
TEST_CONFIG = REPO / "params" / "train_stage1_test.yaml"
GRID = {"x_range": [0, 6.4], "y_range": [-3.2, 3.2], "z_range": [-1.6, 1.6], "voxel_size": 0.4}


def scan(i: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """LiDAR (x y z intensity 0) on a wall at x = 3 + 0.4 (i % 4) m and on the ground z = -1.4 m;
    radar (x y z power doppler) on the wall."""
    wall_x = 3.0 + 0.4 * (i % 4)
    n = 600
    wall = np.stack([np.full(n, wall_x), rng.uniform(-3, 3, n), rng.uniform(-1.4, 1.2, n)], 1)
    ground = np.stack([rng.uniform(0.5, wall_x, n), rng.uniform(-3, 3, n), np.full(n, -1.4)], 1)
    xyz = np.concatenate([wall, ground])
    lidar = np.concatenate([xyz, rng.uniform(0, 100, (2 * n, 1)), np.zeros((2 * n, 1))], 1)
    m = 24
    radar = np.stack([np.full(m, wall_x) + rng.normal(0, 0.05, m), rng.uniform(-3, 3, m),
                      rng.uniform(-1.2, 1.0, m), rng.uniform(5, 30, m), rng.normal(0, 0.3, m)], 1)
    return lidar.astype(np.float32), radar.astype(np.float32)


def make_cache(root: Path, frames: dict[str, int], num_queries: int = 128) -> Path:
    """A label cache at ``root / "cache"`` with ``frames[bag]`` synthetic frames per bag."""
    cfg = from_dict(LabelsConfig, {"grid": GRID, "queries": {"num_queries": num_queries},
                                   "cache": {"shard_frames": 4}})

    def reader(bag, stem, cfg):
        def gen():
            for i in range(frames[bag.name]):
                rng = frame_rng(0, stem, i)
                lidar, radar = scan(i, rng)
                yield label_frame(radar, lidar, np.zeros(3), cfg, rng, f"{stem}:{i}", (i, i))
        return BagFrames(gen(), {"radar_scans": frames[bag.name]})

    bags = []
    for name in frames:
        (root / name).write_bytes(b"synthetic")
        bags.append(root / name)
    build_cache(bags, root / "cache", cfg, progress=False, log=lambda m: None, reader=reader)
    return root / "cache"


def config(cache: Path, *overrides: str):
    return load_train_config(TEST_CONFIG, [f"data.cache=[{cache}]", *overrides])


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return make_cache(tmp_path_factory.mktemp("train"), {"seq.mcap": 10})


def state(model) -> dict:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def test_tiny_run_overfits_a_few_frames(tmp_path):
    cache = make_cache(tmp_path, {"few.mcap": 4})
    cfg = config(cache, "data.val_fraction=0.0", "batch_size=2", "epochs=20", "optim.lr=0.01")
    res = train(cfg, tmp_path / "run")
    rows = [r for r in res.history if r["kind"] == "train"]
    assert len(rows) == 40  # 4 frames / batch 2 = 2 steps per epoch
    first = rows[0]
    last = np.mean([r["occ"] for r in rows[-5:]])
    assert last <= 0.5 * first["occ"], (first["occ"], last)
    # BCE of an untrained net on balanced labels is about ln 2; it must start there
    assert 0.4 < first["occ"] < 1.2
    assert np.mean([r["loss"] for r in rows[-5:]]) <= 0.5 * first["loss"]


AUGMENT = "data.augment={mirror_y_prob: 0.5, yaw_max_deg: 5.0, radar_dropout: 0.2}"


@pytest.mark.parametrize("extra", [(), (AUGMENT, "num_workers=2")], ids=["plain", "augment+workers"])
def test_resume_continues_bit_for_bit(cache, tmp_path, extra):
    # 10 frames, val_fraction 0.25 -> 8 train frames (contiguous tail held out), batch 2: 4 steps/epoch
    straight = train(config(cache, "epochs=2", *extra), tmp_path / "straight")
    assert straight.step == 8 and straight.epochs_done == 2
    first = train(config(cache, "epochs=1", *extra), tmp_path / "resumed")
    assert first.step == 4
    resumed = train(config(cache, "epochs=2", *extra), tmp_path / "resumed", resume=True)
    assert resumed.step == 8
    a, b = state(straight.model), state(resumed.model)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert straight.val == resumed.val
    # the resumed run's metrics.jsonl is the straight run's (minus timings)
    def rows(run):
        out = []
        for line in (tmp_path / run / "metrics.jsonl").read_text().splitlines():
            r = json.loads(line)
            r.pop("steps_per_s", None), r.pop("seconds", None)
            out.append(r)
        return out
    assert rows("straight") == rows("resumed")


def test_resume_mid_epoch_with_cosine_schedule(cache, tmp_path):
    # max_steps stops inside epoch 1 (step 6 of 8); resuming finishes it exactly
    over = ["epochs=2", "schedule.name=cosine", "schedule.warmup_steps=2", "optim.grad_clip=1.0"]
    straight = train(config(cache, *over), tmp_path / "a")
    part = train(config(cache, *over, "max_steps=6"), tmp_path / "b")
    assert part.step == 6 and part.epochs_done == 1
    done = train(config(cache, *over), tmp_path / "b", resume=True)
    assert done.step == 8
    for k, v in state(straight.model).items():
        assert torch.equal(v, state(done.model)[k]), k


def test_outputs_metrics_plot_checkpoint(cache, tmp_path):
    res = train(config(cache, "epochs=2"), tmp_path / "run")
    run = tmp_path / "run"
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    train_rows = [r for r in rows if r["kind"] == "train"]
    epochs = [r for r in rows if r["kind"] == "epoch"]
    assert [r["step"] for r in train_rows] == list(range(1, 9))
    assert [r["epoch"] for r in epochs] == [1, 2]
    for r in train_rows:
        assert math.isclose(r["loss"], r["height1"] + r["height2"] + r["occ"], rel_tol=1e-5)
    val = epochs[-1]["val"]
    assert set(val) >= {"loss", "occ", "query_acc", "occ_iou", "height_mae", "height1_mae"}
    assert 0.0 <= val["query_acc"] <= 1.0 and 0.0 <= val["occ_iou"] <= 1.0 and val["height_mae"] >= 0
    assert val == res.val
    png = (run / "loss_curves.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    ckpt = checkpoint.load(run / "last.pt")
    assert ckpt.metrics == val and ckpt.training["step"] == 8 and ckpt.grid.x_range == (0.0, 6.4)
    assert ckpt.stage == "stage1" and ckpt.training["epochs"] == 2
    assert ckpt.training["data"]["train_frames"] == 8 and ckpt.training["data"]["val_frames"] == 2
    entry = ckpt.training["data"]["caches"][str(cache)]
    assert entry["train_frames"] == 8 and entry["val_frames"] == 2
    assert [Path(b).name for b in entry["bags"]] == ["seq.mcap"]
    assert set(ckpt.extra) >= {"optimizer", "rng", "history", "train_config"}
    # the Predictor's loader rebuilds the trained network from it
    net = ckpt.build_model()
    for k, v in res.model.state_dict().items():
        assert torch.equal(net.state_dict()[k], v), k
    assert (run / "epoch_001.pt").exists() and (run / "epoch_002.pt").exists()
    assert not list(run.glob(".*tmp*"))  # nothing half-written left behind


def test_validation_figures_by_hand(cache, tmp_path):
    """Validation sums reproduce the figures computed directly on the two held-out frames."""
    from rolls_core.data import RollsDataset, collate
    from rolls_core.data.dataset import split_frames

    res = train(config(cache, "epochs=1"), tmp_path / "run")
    _, val_idx = split_frames(cache, 0.25)
    assert val_idx.tolist() == [8, 9]  # one bag: the contiguous tail
    batch = collate([RollsDataset(cache)[i] for i in val_idx])
    model = res.model.eval()
    with torch.no_grad():
        out = model(batch["radar_points"], batch["radar_batch_idx"], 2, batch["queries"])
    pred, lab = out["occ_logits"] > 0, batch["query_labels"] > 0.5
    m = batch["radar_mask"] & batch["height_valid"]
    assert math.isclose(res.val["query_acc"], (pred == lab).float().mean().item(), rel_tol=1e-6)
    iou = (pred & lab).sum() / ((pred | lab).sum())
    assert math.isclose(res.val["occ_iou"], iou.item(), rel_tol=1e-6)
    mae = (out["height2"] - batch["height_map"])[m].abs().mean().item()
    assert math.isclose(res.val["height_mae"], mae, rel_tol=1e-5)


def test_augmentation_changes_the_run(cache, tmp_path):
    """The augmented runs above are not trivially equal: augmentation does change the weights."""
    a = train(config(cache, "epochs=1"), tmp_path / "a")
    b = train(config(cache, "epochs=1", AUGMENT), tmp_path / "b")
    assert not torch.equal(state(a.model)["height1.conv.weight"], state(b.model)["height1.conv.weight"])


def test_init_from_copies_matching_weights(cache, tmp_path):
    src = train(config(cache, "epochs=1"), tmp_path / "src")
    # a model with another occupancy MLP width: everything but the occupancy head is copied
    cfg = config(cache, "epochs=1", f"init_from={tmp_path / 'src' / 'last.pt'}", "model.occ_hidden=[12]",
                 "optim.lr=1e-12", "optim.weight_decay=0")
    dst = train(cfg, tmp_path / "dst")
    a, b = state(src.model), state(dst.model)
    copied = [k for k in a if not k.startswith("occ_head.") and a[k].is_floating_point()
              and not k.endswith(("running_mean", "running_var"))]
    assert len(copied) > 20
    for k in copied:  # lr 1e-12: the weights are still the initial ones, i.e. the source's
        torch.testing.assert_close(b[k], a[k], atol=1e-9, rtol=0, msg=k)
    assert b["occ_head.first.weight"].shape != a["occ_head.first.weight"].shape
    with pytest.raises(RollsError, match="does not exist"):
        config(cache, f"init_from={tmp_path / 'missing.pt'}")


def test_several_caches_and_a_validation_cache(cache, tmp_path):
    from rolls_core.train.datasets import open_splits

    (tmp_path / "b").mkdir()
    other = make_cache(tmp_path / "b", {"x.mcap": 3, "y.mcap": 3})
    cfg = config(cache, f"data.cache=[{cache}, {other}]", "data.val_fraction=0.5")
    s = open_splits(cfg.data, cfg.seed)
    # seq: one bag of 10 -> last 5 held out; x/y: two bags -> one whole bag (3 frames) held out
    assert (s.n_train, s.n_val) == (5 + 3, 5 + 3)
    cfg = config(cache, f"data.val_cache=[{other}]")
    s = open_splits(cfg.data, cfg.seed)
    assert (s.n_train, s.n_val) == (10, 6)
    res = train(config(cache, f"data.val_cache=[{other}]", "epochs=1"), tmp_path / "run")
    assert res.step == 5 and 0.0 <= res.val["query_acc"] <= 1.0
    # a cache labelled on another grid cannot be mixed in
    man = json.loads((other / "manifest.json").read_text())
    man["grid"]["voxel_size"] = [0.2, 0.2, 0.2]
    (other / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(RollsError, match="built on different grids"):
        open_splits(config(cache, f"data.val_cache=[{other}]").data, 0)


def test_lr_schedules():
    cfg = load_train_config(TEST_CONFIG, ["data.cache=[x]", "optim.lr=1.0", "schedule.name=cosine",
                                          "schedule.warmup_steps=2", "schedule.min_lr_ratio=0.1"])
    assert [lr_at(s, 12, cfg) for s in (0, 1)] == [0.5, 1.0]
    assert math.isclose(lr_at(7, 12, cfg), 0.1 + 0.9 * 0.5)  # half way through the decay
    assert math.isclose(lr_at(12, 12, cfg), 0.1)
    cfg.schedule.name = "onecycle"
    cfg.schedule.pct_start = 0.25
    assert math.isclose(lr_at(0, 12, cfg), 1 / 25) and math.isclose(lr_at(3, 12, cfg), 1.0)
    cfg.schedule.name = "none"
    assert lr_at(11, 12, cfg) == 1.0


def test_lr_scale_splits_the_groups_by_parameter_name():
    from rolls_core.grid import GridSpec
    from rolls_core.model import ModelConfig, RollsNet
    from rolls_core.train.loop import scaled_groups

    cfg = load_train_config(TEST_CONFIG, ["data.cache=[x]", "optim.lr_scale={occ_head.gate: 25, occ_head: 2}"])
    assert cfg.optim.lr_scale == {"occ_head.gate": 25, "occ_head": 2}
    net = RollsNet(ModelConfig(point_channels=(8,), plane_channels=4, backbone_channels=(4,), tpv_channels=4,
                               occ_hidden=(8,), fusion="gated"), GridSpec.from_dict(
        {"x_range": [0, 4], "y_range": [-2, 2], "z_range": [0, 2], "voxel_size": 0.5}))
    groups = scaled_groups([{"params": list(net.parameters()), "lr_scale": 0.5}], net, cfg.optim.lr_scale)
    by_scale = {g["lr_scale"]: {n for n, p in net.named_parameters() if any(p is q for q in g["params"])} for g in groups}
    assert by_scale[12.5] == {"occ_head.gate.weight", "occ_head.gate.bias"}  # the longest prefix wins
    assert by_scale[1.0] and all(n.startswith("occ_head.") and "gate" not in n for n in by_scale[1.0])
    assert all(not n.startswith("occ_head.") for n in by_scale[0.5])
    assert sum(len(g["params"]) for g in groups) == len(list(net.parameters()))
    assert scaled_groups([{"params": []}], net, {}) == [{"params": []}]  # no scale: the groups as they are
    with pytest.raises(RollsError, match="no parameter of the model is named occ_head.gates"):
        scaled_groups(groups, net, {"occ_head.gates": 2})
    for bad in ("{occ_head: 0}", "{occ_head: yes}", "[occ_head]"):
        with pytest.raises(RollsError, match="lr_scale"):
            load_train_config(TEST_CONFIG, ["data.cache=[x]", f"optim.lr_scale={bad}"])


def test_bad_configs_raise_rolls_error(cache, tmp_path):
    with pytest.raises(RollsError, match=r"optim: unknown key\(s\) \['learning_rate'\]"):
        config(cache, "optim.learning_rate=1")
    with pytest.raises(RollsError, match="objective: unknown 'stage9'"):
        config(cache, "objective=stage9")
    with pytest.raises(RollsError, match="no manifest.json"):
        train(config(tmp_path / "nowhere"), tmp_path / "run")
    with pytest.raises(RollsError, match="fewer than batch_size 64"):
        train(config(cache, "batch_size=64"), tmp_path / "run")
    with pytest.raises(RollsError, match="holds no last.pt"):
        train(config(cache, "epochs=1"), tmp_path / "run", resume=True)
    train(config(cache, "epochs=1"), tmp_path / "run")
    with pytest.raises(RollsError, match="already holds a run"):
        train(config(cache, "epochs=1"), tmp_path / "run")
    with pytest.raises(RollsError, match=r"differs .* in \['optim.lr'\]"):
        train(config(cache, "epochs=2", "optim.lr=0.5"), tmp_path / "run", resume=True)


def test_cli_bad_config_is_one_line_exit_1(cache, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(TEST_CONFIG.read_text() + "optimiser: {lr: 1}\n")
    proc = subprocess.run([sys.executable, "-m", "rolls_core.cli", "train", "--config", str(bad), "--out",
                           str(tmp_path / "run"), f"data.cache=[{cache}]"], capture_output=True, text=True,
                          cwd=REPO, timeout=120)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rolls train: error: ") and "'optimiser'" in lines[0]
    assert not (tmp_path / "run").exists()
