"""The ``occupancy_node`` executable as a user starts it: clean refusal of a missing or
foreign checkpoint, ``--help``, and Ctrl-C without a traceback."""
from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from test_node_support import random_checkpoint

EXE = Path(sys.executable).with_name("occupancy_node")
ROOT = Path(__file__).resolve().parents[1]


def _env() -> dict:
    return {**os.environ, "ROS_DOMAIN_ID": str(random.randint(100, 200)), "OMP_NUM_THREADS": "1"}


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([str(EXE), *args], capture_output=True, text=True, timeout=timeout, env=_env(), cwd=ROOT)


def test_help_lists_every_parameter():
    from rolls_ros.params import PARAMS

    proc = _run("--help")
    assert proc.returncode == 0, proc.stderr
    for spec in PARAMS:
        assert spec.name in proc.stdout


@pytest.mark.parametrize("kind", ["missing", "foreign", "not_torch"])
def test_bad_checkpoint_stops_at_start_with_one_line(tmp_path, kind):
    path = tmp_path / f"{kind}.pt"
    if kind == "foreign":
        import torch

        torch.save({"weights": torch.zeros(3)}, path)  # somebody else's checkpoint
    elif kind == "not_torch":
        path.write_text("not a checkpoint\n")
    proc = _run("--ros-args", "-p", f"checkpoint:={path}")
    assert proc.returncode == 1, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "cannot start" in lines[0] and str(path) in lines[0], proc.stderr


@pytest.mark.parametrize("arg, why", [("threads:=0", "out of range"), ("threads:=two", "threads"),
                                      ("device:=tpu", "not one of cpu, cuda, auto")])
def test_bad_parameter_on_the_command_line_stops_at_start(arg, why):
    proc = _run("--ros-args", "-p", arg)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "cannot start" in proc.stderr and why in proc.stderr, proc.stderr


def test_bad_parameter_file_value_stops_at_start(tmp_path):
    params = tmp_path / "p.yaml"
    params.write_text("occupancy_node:\n  ros__parameters:\n    radar_to_grid:\n      rpy: [0.0, 0.0, 9.0]\n")
    proc = _run("--ros-args", "--params-file", str(params))
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert "radar_to_grid.rpy" in proc.stderr and "outside" in proc.stderr


def test_ctrl_c_shuts_down_without_traceback(tmp_path):
    ckpt = random_checkpoint(tmp_path / "random.pt")
    proc = subprocess.Popen([str(EXE), "--ros-args", "--params-file", str(ROOT / "params" / "occupancy_node.yaml"),
                             "-p", f"checkpoint:={ckpt}"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=_env(), cwd=ROOT)
    lines: list[str] = []
    started = threading.Event()

    def read():
        for line in proc.stdout:
            lines.append(line)
            if "model random-test:" in line:
                started.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert started.wait(120), "".join(lines)
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 0, "".join(lines)
    finally:
        if proc.poll() is None:
            proc.kill()
    reader.join(5)
    assert "Traceback" not in "".join(lines), "".join(lines)
