"""The ONNX export and the onnxruntime backend against the torch backend, on the bundled model."""
from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from rolls_core.benchmarks.predictor import radar_like_points
from rolls_core.checkpoint import DEFAULT_CHECKPOINT, load, with_calibration
from rolls_core.errors import RollsError


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """(checkpoint, the `rolls export` file of the bundled model)."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    from rolls_core.cli import main

    out = tmp_path_factory.mktemp("onnx") / "default.onnx"
    assert main(["export", "--onnx", str(out), str(DEFAULT_CHECKPOINT)]) == 0
    return load(DEFAULT_CHECKPOINT), out


def _pair(ckpt, onnx_path):
    from rolls_core.inference import Predictor

    return Predictor(ckpt, threads=1), Predictor(ckpt, threads=1, backend="onnxruntime", onnx_path=onnx_path)


def _band_peak(predictor, result) -> np.ndarray:
    """``[X, Y]`` the unrounded peak probability over the result's obstacle band (the published grid / 100)."""
    g, cfg = predictor.grid, predictor.obstacle
    lo, hi = cfg.band_z(result.ground_z)
    z_lo = g.z_range[0] + np.arange(g.shape[2]) * g.voxel_size[2]
    return result.occupancy[:, :, (z_lo + g.voxel_size[2] > lo) & (z_lo < hi)].max(axis=-1)


def test_export_records_the_checkpoint_and_loads_in_onnxruntime(exported):
    import onnx
    import onnxruntime as ort

    ckpt, path = exported
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert meta["model_id"] == ckpt.model_id
    assert json.loads(meta["grid"]) == ckpt.grid.to_dict()
    t, b = ckpt.temperature_bias  # the bundled model's fitted calibration (identity when it has none)
    assert json.loads(meta["calibration"]) == {"temperature": t, "bias": b}
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    X, Y, Z = ckpt.grid.shape
    C = ckpt.model_config.plane_channels
    assert {i.name: i.shape for i in session.get_inputs()} == {"bev": [1, C, X, Y], "fv": [1, C, Y, Z],
                                                               "sv": [1, C, X, Z]}
    outputs = {o.name: o.shape for o in session.get_outputs()}
    assert outputs["occupancy"] == [X, Y, Z] and outputs["height"] == [X, Y]
    assert ("bev_seg" in outputs) == ("bev_seg" in ckpt.heads)


def test_backends_agree_on_probabilities_and_exactly_on_the_grid(exported):
    ckpt, path = exported
    torch_p, ort_p = _pair(ckpt, path)
    for n, seed in ((0, 0), (300, 1), (1000, 2), (3000, 3)):  # an empty scan included
        pts = radar_like_points(ckpt.grid, n, seed=seed)
        a, b = torch_p.predict(pts), ort_p.predict(pts)
        assert b.occupancy.shape == a.occupancy.shape and b.occupancy.dtype == np.float32
        assert np.abs(a.occupancy - b.occupancy).max() < 1e-4
        assert np.abs(a.height_map - b.height_map).max() < 1e-4
        assert a.ground_z == b.ground_z
        # the published grid is the same, except a cell whose band peak (0..100) lies within float32
        # error of a rounding boundary (x.5) may round the other way: 1 cell in 40 frames measured
        differ = a.obstacle_grid != b.obstacle_grid
        assert differ.sum() <= 2 and np.abs(a.obstacle_grid.astype(int) - b.obstacle_grid)[differ].max(initial=0) <= 1
        peak = 100.0 * _band_peak(torch_p, a)
        assert (np.abs(peak[differ] % 1.0 - 0.5) < 1e-2).all()
        np.testing.assert_array_equal(a.obstacle_grid == -1, b.obstacle_grid == -1)
        if a.bev_seg is not None:  # an argmax: equal unless two class logits tie within float error
            assert (a.bev_seg == b.bev_seg).mean() > 0.999


def test_bev_seg_later_matches_bev_seg_now(exported):
    ckpt, path = exported
    if "bev_seg" not in ckpt.heads:
        pytest.skip("the bundled model has no BEV segmentation head")
    _, ort_p = _pair(ckpt, path)
    pts = radar_like_points(ckpt.grid, 1000, seed=5)
    now = ort_p.predict(pts).bev_seg
    later = ort_p.predict(pts, bev_seg=False)
    assert later.bev_seg is None
    np.testing.assert_array_equal(ort_p.finish_bev_seg(), now)
    assert ort_p.finish_bev_seg() is None  # nothing pending any more


def test_calibration_is_applied_identically(exported, tmp_path):
    from rolls_core.export import export_onnx
    from rolls_core.inference import Predictor

    ckpt, uncalibrated = exported
    calibrated = load(with_calibration(DEFAULT_CHECKPOINT, {"temperature": 2.0, "bias": -0.5}, tmp_path / "cal.pt"))
    path = export_onnx(calibrated, tmp_path / "cal.onnx")
    torch_p, ort_p = _pair(calibrated, path)
    pts = radar_like_points(calibrated.grid, 1000, seed=7)
    logits = ort_p.logits(pts)
    assert np.abs(logits - torch_p.logits(pts)).max() < 1e-4  # the uncalibrated logits agree
    prob = ort_p.predict(pts).occupancy
    np.testing.assert_allclose(prob, 1.0 / (1.0 + np.exp(-(logits / 2.0 - 0.5))), atol=1e-6)  # p = sigmoid(l / T + b)
    assert np.abs(prob - torch_p.predict(pts).occupancy).max() < 1e-4
    # a file exported without the calibration is refused for the calibrated checkpoint
    with pytest.raises(RollsError, match="calibration"):
        Predictor(calibrated, threads=1, backend="onnxruntime", onnx_path=uncalibrated)


def test_exports_on_the_fly_into_the_cache_once(exported, tmp_path, monkeypatch):
    from rolls_core.inference import Predictor

    ckpt, _ = exported
    monkeypatch.setenv("ROLLS_CACHE_DIR", str(tmp_path))
    first = Predictor(ckpt, threads=1, backend="onnxruntime")._onnx.path
    assert first.parent == tmp_path / "onnx" and first.name.startswith(ckpt.model_id)
    stamp = first.stat().st_mtime_ns
    assert Predictor(ckpt, threads=1, backend="onnxruntime")._onnx.path == first
    assert first.stat().st_mtime_ns == stamp  # reused, not exported again
    assert [p.name for p in (tmp_path / "onnx").iterdir()] == [first.name]  # no temporary left behind


def test_missing_onnxruntime_is_one_clear_error(monkeypatch):
    from rolls_core.inference import Predictor
    from rolls_ros.params import NodeConfig
    from rolls_ros.predictor import load_predictor

    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # makes `import onnxruntime` fail
    with pytest.raises(RollsError, match=r"'onnxruntime'.*not installed.*\[onnx\]"):
        Predictor.from_checkpoint(None, threads=1, backend="onnxruntime")
    with pytest.raises(RollsError, match=r"'onnxruntime'.*not installed"):
        load_predictor(NodeConfig(), backend="onnxruntime")
    assert load_predictor(NodeConfig()).backend == "torch"  # the node's default runs without it


def test_unknown_backend_and_unsupported_combinations_are_refused():
    from rolls_core.inference import Predictor

    with pytest.raises(RollsError, match="backend must be one of torch, onnxruntime"):
        Predictor.from_checkpoint(None, backend="tensorrt")
    with pytest.raises(RollsError, match="onnxruntime runs the fast path on the cpu"):
        Predictor.from_checkpoint(None, backend="onnxruntime", mode="naive")


def test_bench_times_both_backends_at_one_thread(exported, tmp_path):
    import torch

    from rolls_core.benchmarks.predictor import backends_case

    threads = torch.get_num_threads()
    res = json.loads(json.dumps(backends_case(tmp_path, runs=5)))  # JSON-able
    assert res["threads"] == 1 and res["model"] == exported[0].model_id
    for name in ("torch", "onnxruntime"):
        assert res[name]["runs"] == 5 and 0 < res[name]["p50_ms"] <= res[name]["p99_ms"]
    assert res["ratio_p50"] == pytest.approx(res["onnxruntime"]["p50_ms"] / res["torch"]["p50_ms"])
    assert torch.get_num_threads() == threads  # restored


def test_a_gated_fusion_exports_the_same_occupancy(tmp_path):
    """``fusion: gated`` through the graph: the gate scales the FV / SV terms as the torch fast path."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    import torch

    from rolls_core import checkpoint
    from rolls_core.cli import main
    from rolls_core.grid import GridSpec
    from rolls_core.model import ModelConfig
    from rolls_core.model.downstream import build_net

    grid = GridSpec(x_range=(0.0, 8.0), y_range=(-3.2, 3.2), z_range=(-0.2, 3.0), voxel_size=0.4)  # 20 x 16 x 8
    cfg = ModelConfig(point_channels=(16,), plane_channels=8, backbone_channels=(8, 16), tpv_channels=8,
                      occ_hidden=(16,), fusion="gated")
    torch.manual_seed(0)
    net = build_net(cfg, grid, {"bev_seg": {"unet_channels": [8, 16], "bev_stride": 2}})
    with torch.no_grad():  # non-trivial BatchNorm statistics, a varying gate, probabilities spread over (0, 1)
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.5)
                m.running_var.uniform_(0.5, 2.0)
        net.occ_head.gate.weight.normal_(0, 1.0)
        net.occ_head.gate.bias.normal_(0, 0.5)
        for m in net.occ_head.modules():
            if isinstance(m, torch.nn.Linear):
                m.weight.mul_(4.0)
    ckpt_path = checkpoint.save(tmp_path / "gated.pt", net.eval(), stage="bev_seg")
    out = tmp_path / "gated.onnx"
    assert main(["export", "--onnx", str(out), str(ckpt_path)]) == 0
    torch_p, ort_p = _pair(load(ckpt_path), out)
    pts = radar_like_points(grid, 300, seed=4)
    a, b = torch_p.predict(pts), ort_p.predict(pts)
    assert a.occupancy.std() > 0.01 and np.abs(a.occupancy - b.occupancy).max() < 1e-4
    assert (a.bev_seg == b.bev_seg).mean() > 0.99


def test_the_radar_evidence_term_exports_and_a_mismatched_file_is_refused(tmp_path):
    """``model.evidence_reach``: the graph takes the evidence volume as an input and adds it before
    the calibration, so both backends publish the same occupancy; the file of the network without
    the term is refused for it (another model_id)."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    import torch

    from rolls_core import checkpoint
    from rolls_core.cli import main
    from rolls_core.grid import GridSpec
    from rolls_core.inference import Predictor
    from rolls_core.model import ModelConfig, RollsNet

    grid = GridSpec(x_range=(0.0, 8.0), y_range=(-3.2, 3.2), z_range=(-0.2, 3.0), voxel_size=0.4)  # 20 x 16 x 8
    small = dict(point_channels=(16,), plane_channels=8, backbone_channels=(8, 16), tpv_channels=8, occ_hidden=(16,))
    torch.manual_seed(0)
    net = RollsNet(ModelConfig(**small, evidence_reach=2), grid)
    with torch.no_grad():
        net.evidence.weight.normal_(0, 1.0)  # it starts at 0: weights that move the logits
    ev_path = checkpoint.save(tmp_path / "ev.pt", net.eval())
    out = tmp_path / "ev.onnx"
    assert main(["export", "--onnx", str(out), str(ev_path)]) == 0
    torch_p, ort_p = _pair(load(ev_path), out)
    pts = radar_like_points(grid, 300, seed=5)
    a, b = torch_p.predict(pts), ort_p.predict(pts)
    assert np.abs(a.occupancy - b.occupancy).max() < 1e-4
    np.testing.assert_allclose(torch_p.logits(pts), ort_p.logits(pts), atol=1e-4)
    without = RollsNet(ModelConfig(**small), grid)
    without.load_state_dict({k: v for k, v in net.state_dict().items() if not k.startswith("evidence.")})
    moved = np.abs(torch_p.logits(pts) - Predictor(load(checkpoint.save(tmp_path / "plain.pt", without.eval())),
                                                    threads=1).logits(pts)).max()
    assert moved > 0.1  # the term is in what both backends agree on
    plain_onnx = tmp_path / "plain.onnx"  # the file of the same network without the term is another model's
    assert main(["export", "--onnx", str(plain_onnx), str(tmp_path / "plain.pt")]) == 0
    with pytest.raises(RollsError, match="model_id"):
        Predictor(load(ev_path), threads=1, backend="onnxruntime", onnx_path=plain_onnx)
