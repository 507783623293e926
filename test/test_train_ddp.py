"""Two CPU processes (gloo) compute the same training as one process on the same global batch."""
import os
import socket
import subprocess
import sys

import pytest
import torch
import torch.multiprocessing as mp

from rolls_core.train import train
from rolls_core.train.distributed import GlobalBatchNorm
from test_train import REPO, TEST_CONFIG, config, make_cache, state

# batch 4 over 2 processes = 2 frames each; 8 training frames -> 2 optimizer steps. Augmentation
# is off (the test config): its random draws differ per process by design.
OVERRIDES = ("batch_size=4", "epochs=1", "optim.lr=1e-3")  # = LR, STEPS below


LR, STEPS = 1e-3, 2


def assert_weights_match(a: torch.Tensor, b: torch.Tensor, name: str) -> None:
    """Weights after a few AdamW steps, one process vs two. Adam's first steps move each weight by
    about lr * sign(grad), so an element whose gradient is ~0 (float32 summation-order noise, which
    differs between one process and a gloo all-reduce) may step either way: such elements may
    differ by up to 2 * lr * steps. Everything else, and at least 99% of each tensor, must agree
    to float32 precision; a missing all-reduce or a per-process BatchNorm breaks that."""
    close = torch.isclose(a, b, atol=1e-6, rtol=1e-5)
    assert close.float().mean() >= 0.99, f"{name}: only {close.float().mean():.3f} of the elements agree"
    assert (a - b).abs().max() <= 2 * LR * STEPS + 1e-6, name


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, cache, out, results) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    res = train(config(cache, *OVERRIDES), out)
    assert any(isinstance(m, GlobalBatchNorm) for m in res.model.modules())
    torch.save({"state": state(res.model), "grads": {n: p.grad.clone() for n, p in res.model.named_parameters()},
                "val": res.val, "history": res.history}, results / f"rank{rank}.pt")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return make_cache(tmp_path_factory.mktemp("ddp"), {"seq.mcap": 10})


def test_two_processes_match_one(cache, tmp_path):
    single = train(config(cache, *OVERRIDES), tmp_path / "single")
    single_grads = {n: p.grad for n, p in single.model.named_parameters()}
    mp.spawn(_worker, args=(2, free_port(), cache, tmp_path / "ddp", tmp_path), nprocs=2, join=True)
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    # DDP's all-reduce leaves the same gradient on both processes, so their weights stay identical
    for n in r0["grads"]:
        assert torch.equal(r0["grads"][n], r1["grads"][n]), n
    for k in r0["state"]:
        assert torch.equal(r0["state"][k], r1["state"][k]), k
    # ... and equal to one process on the whole global batch (BatchNorm statistics and the masked
    # height means taken over the global batch)
    # (float32 sums over the batch in another order: measured max error 6e-6 to 1.3e-5 of the
    # tensor's largest entry, depending on thread counts)
    ref = state(single.model)
    for n, g in single_grads.items():
        assert (r0["grads"][n] - g).abs().max() <= 1e-4 * g.abs().max(), n
    for k, v in ref.items():
        if v.is_floating_point():
            assert_weights_match(r0["state"][k], v, k)
        else:
            assert torch.equal(r0["state"][k], v), k
    tr = [r for r in single.history if r["kind"] == "train"]
    tr0 = [r for r in r0["history"] if r["kind"] == "train"]
    assert len(tr) == len(tr0) == 2
    for a, b in zip(tr, tr0):
        for k in ("loss", "height1", "height2", "occ"):
            assert b[k] == pytest.approx(a[k], rel=1e-5), k
    for k, v in single.val.items():
        assert r0["val"][k] == pytest.approx(v, rel=1e-5, abs=1e-7), k
    # only rank 0 wrote the run directory, and its checkpoint holds the shared weights
    saved = torch.load(tmp_path / "ddp" / "last.pt", weights_only=True)["state_dict"]
    for k, v in saved.items():
        assert torch.equal(v, r0["state"][k]), k


def test_torchrun_cli(cache, tmp_path):
    """The documented command: ``torchrun --nproc_per_node 2 -m rolls_core.cli train ...``."""
    args = ["--config", str(TEST_CONFIG), f"data.cache=[{cache}]", *OVERRIDES]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    one = subprocess.run([sys.executable, "-m", "rolls_core.cli", "train", "--out", str(tmp_path / "one"), *args],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=180)
    assert one.returncode == 0, one.stderr
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                          "--master_port", str(free_port()), "-m", "rolls_core.cli", "train",
                          "--out", str(tmp_path / "two"), *args],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=180)
    assert two.returncode == 0, two.stderr
    assert "2 process(es)" in two.stderr
    a = torch.load(tmp_path / "one" / "last.pt", weights_only=True)
    b = torch.load(tmp_path / "two" / "last.pt", weights_only=True)
    for k, v in a["state_dict"].items():
        if v.is_floating_point():
            assert_weights_match(b["state_dict"][k], v, k)
        else:
            assert torch.equal(b["state_dict"][k], v), k
