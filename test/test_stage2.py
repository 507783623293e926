"""The LiDAR teacher and stage 2: the teacher reads no radar, stage 2 starts from the stage-1
weights, agrees with the teacher more as it trains, and refuses a radar "teacher"."""

import numpy as np
import pytest
import torch

from rolls_core.data import RollsDataset, collate
from rolls_core.errors import RollsError
from rolls_core.model import RollsNet
from rolls_core.train import OBJECTIVES, load_train_config, train
from rolls_core.train.distributed import Dist
from test_train import make_cache

SMALL = ["model.point_channels=[8]", "model.pool_groups=[2,2,2]", "model.plane_channels=8",
         "model.backbone_channels=[8,16]", "model.tpv_channels=8", "model.occ_hidden=[16]"]
COMMON = ["num_workers=0", "device=cpu", "threads=1", "progress=false", "data.augment=null", "log_every=1"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A cache, a stage-1 run and a teacher run on it."""
    root = tmp_path_factory.mktemp("stage2")
    cache = make_cache(root, {"seq.mcap": 8})
    base = [f"data.cache=[{cache}]", *COMMON, *SMALL, "batch_size=2", "epochs=3", "optim.lr=0.01",
            "data.val_fraction=0.25"]
    stage1 = train(load_train_config("params/train_stage1.yaml", base), root / "stage1")
    teacher = train(load_train_config("params/train_teacher.yaml", base), root / "teacher")
    return {"root": root, "cache": cache, "stage1": stage1, "teacher": teacher}


def stage2_config(runs, *extra):
    r = runs["root"]
    return load_train_config("params/train_stage2.yaml", [
        f"data.cache=[{runs['cache']}]", *COMMON, *SMALL, f"init_from={r / 'stage1' / 'last.pt'}",
        f"objective_options.teacher={r / 'teacher' / 'last.pt'}", "objective_options.voxel_samples=256",
        "data.val_fraction=0.25", *extra])


def test_teacher_ignores_radar(runs):
    """Same batch with the radar points moved, dropped or replaced: identical teacher loss and
    gradients (the radar mask is not used either)."""
    cfg = load_train_config("params/train_teacher.yaml", [f"data.cache=[{runs['cache']}]", *COMMON, *SMALL])
    obj = OBJECTIVES["teacher"](cfg, runs["teacher"].model.grid, Dist())
    torch.manual_seed(0)
    model = obj.build_model().eval()  # eval: BatchNorm uses running stats, so two calls compare exactly
    ds = RollsDataset(runs["cache"])
    batch = collate([ds[0], ds[1]])
    other = dict(batch)
    rng = np.random.default_rng(0)
    other["radar_points"] = torch.from_numpy(rng.uniform(-3, 3, (40, 5)).astype(np.float32))
    other["radar_batch_idx"] = torch.from_numpy(rng.integers(0, 2, 40))
    other["radar_mask"] = ~batch["radar_mask"]

    def loss_and_grads(b):
        model.zero_grad()
        terms = obj.loss(model, b)
        terms["loss"].backward()
        return terms, [p.grad.clone() for p in model.parameters() if p.grad is not None]

    t1, g1 = loss_and_grads(batch)
    t2, g2 = loss_and_grads(other)
    assert {k: v.item() for k, v in t1.items()} == {k: v.item() for k, v in t2.items()}
    assert len(g1) > 10 and all(torch.equal(a, b) for a, b in zip(g1, g2))
    # ... while the LiDAR input does matter
    moved = dict(batch, lidar_points=batch["lidar_points"] + torch.tensor([0.4, 0.0, 0.0, 0.0, 0.0]))
    assert obj.loss(model, moved)["loss"].item() != t1["loss"].item()
    # and the teacher's height mask is the LiDAR cells: every valid cell, radar or not
    assert torch.equal(obj.height_mask(batch), batch["height_valid"])


def test_teacher_needs_lidar_input(runs):
    cfg = load_train_config("params/train_teacher.yaml", [f"data.cache=[{runs['cache']}]", *COMMON,
                                                           "model.input_key=radar", "batch_size=2"])
    with pytest.raises(RollsError, match="teacher needs model.input_key: lidar"):
        train(cfg, runs["root"] / "bad_teacher")


def test_stage2_starts_from_the_stage1_weights(runs, tmp_path):
    """With lr 1e-12 one step leaves the weights where init_from put them: the stage-1 model's."""
    res = train(stage2_config(runs, "batch_size=2", "max_steps=1", "optim.lr=1e-12", "optim.weight_decay=0",
                              "data.val_fraction=0.0"), tmp_path / "s2")
    src = dict(runs["stage1"].model.named_parameters())
    for name, p in res.model.named_parameters():
        torch.testing.assert_close(p.detach(), src[name].detach(), atol=1e-9, rtol=0, msg=name)
    # ... which is not where the loop's own (seeded) initialisation would have put them
    torch.manual_seed(0)
    fresh = RollsNet(res.model.cfg, res.model.grid)
    assert not torch.allclose(fresh.occ_head.first.weight, src["occ_head.first.weight"])


def test_stage2_loss_falls(runs, tmp_path):
    res = train(stage2_config(runs, "batch_size=2", "epochs=4", "optim.lr=3e-3"), tmp_path / "s2")
    rows = [r for r in res.history if r["kind"] == "train"]
    assert {"agree_query", "agree_voxel", "height1", "height2", "occ"} <= set(rows[0])
    assert all(r["agree_query"] >= -1e-6 and r["agree_voxel"] >= -1e-6 for r in rows)  # KL >= 0
    first, last = np.mean([r["loss"] for r in rows[:3]]), np.mean([r["loss"] for r in rows[-3:]])
    assert last < first, (first, last)
    val = res.val
    assert 0.0 <= val["teacher_iou"] <= 1.0 and val["teacher_mae"] >= 0.0 and val["teacher_kl"] >= 0.0


def test_stage2_agreement_alone_pulls_the_student_to_the_teacher(runs, tmp_path):
    """Stage-1 weights 0, a confident teacher with an arbitrary opinion (random weights, last
    layer x 20): only the KL terms train, and the dense KL to the teacher on held-out frames falls."""
    from rolls_core import checkpoint

    grid = runs["teacher"].model.grid
    cfg = load_train_config("params/train_teacher.yaml", [f"data.cache=[{runs['cache']}]", *COMMON, *SMALL])
    torch.manual_seed(1)
    teacher = RollsNet(cfg.model, grid)
    with torch.no_grad():
        teacher.occ_head.rest[-1].weight.mul_(20.0)
    checkpoint.save(tmp_path / "teacher.pt", teacher, stage="teacher")
    cfg = stage2_config(runs, f"objective_options.teacher={tmp_path / 'teacher.pt'}", "loss.w1=0", "loss.w2=0",
                        "loss.w3=0", "objective_options.voxel_samples=2048")
    obj = OBJECTIVES["stage2"](cfg, grid, Dist())
    torch.manual_seed(0)
    model = obj.build_model()
    ds = RollsDataset(runs["cache"])
    train_batch, held_out = collate([ds[i] for i in range(4)]), collate([ds[6], ds[7]])

    def held_out_kl():
        model.eval()
        kl = obj.val_metrics({k: float(v) for k, v in obj.val_sums(model, held_out).items()})["teacher_kl"]
        model.train()
        return kl

    before = held_out_kl()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(40):
        terms = obj.loss(model, train_batch)
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
    after = held_out_kl()
    assert before > 0.05 and after < 0.5 * before, (before, after)


def test_stage2_option_errors(runs, tmp_path):
    r = runs["root"]
    with pytest.raises(RollsError, match="needs objective_options.teacher"):
        stage2_config(runs, "objective_options.teacher=''")
    with pytest.raises(RollsError, match="stage 2 needs the LiDAR teacher"):
        train(stage2_config(runs, f"objective_options.teacher={r / 'stage1' / 'last.pt'}"), tmp_path / "x")
    with pytest.raises(RollsError, match="unknown key"):
        stage2_config(runs, "objective_options.temperature=2")
