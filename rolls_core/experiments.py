"""Experiment plumbing for the scripts in ``scripts/``: simulated bags made only when missing,
label caches, and training runs named by their resolved config and trained, reused or resumed
to a step budget.

* :func:`ensure_bag` -- a simulated rosbag2, simulated only when it is not there yet;
* :func:`ensure_cache` -- ``rolls labels`` of some bags (the cache reuses itself by its key);
* :func:`run_dir_for` -- ``WORK/runs/<name>-<hash>``, the hash of the resolved training config;
* :func:`steps_done` / :func:`train_or_resume` -- a run reused when it reached its budget,
  resumed when it holds fewer steps, started when it holds none.

Plain functions over paths: what an experiment trains and compares stays in its script.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

Log = Callable[[str], None]


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def ensure_bag(spec: tuple[str, str, int], out_dir: str | Path, frames: int, sim: dict | None = None, *,
               prefix: str = "", hashed: bool = False, workers: int = 1, log: Log = _stderr) -> Path:
    """The simulated rosbag2 of ``spec = (scenario, weather, seed)`` with ``frames`` LiDAR scans
    (10 Hz), at ``out_dir/<prefix><scenario>_<weather>_<seed>``.

    Simulated only when that folder holds no ``metadata.yaml``: the simulator writes a bag under
    a temporary name and renames it when finished, so a bag that is there is whole.

    Args:
        sim: further :class:`~rolls_core.sim.SimConfig` values, e.g. ``{"lidar": {"beams": 32}}``.
        hashed: append ``-<8 hex digits>`` of the resolved SimConfig's hash to the name, so that
            another setting (frames, sensor models) is another bag; without it a bag is reused by
            its name alone, whatever settings made it.
        workers: processes computing frames (the same bytes as one).
    Returns the bag's folder.
    """
    from .config import config_hash, from_dict, to_dict
    from .sim import SimConfig, simulate_bag

    scenario, weather, seed = spec
    cfg = from_dict(SimConfig, {"scenario": scenario, "weather": weather, "frames": frames, "seed": seed,
                                **(sim or {})}, "sim")
    name = f"{prefix}{scenario}_{weather}_{seed}"
    bag = Path(out_dir) / (f"{name}-{config_hash(to_dict(cfg))[:8]}" if hashed else name)
    if not (bag / "metadata.yaml").exists():
        log(f"simulating {bag} ({frames} LiDAR frames)")
        bag.parent.mkdir(parents=True, exist_ok=True)
        simulate_bag(cfg, bag, progress=False, workers=workers)
    return bag


def ensure_cache(bags: Sequence[str | Path], out: str | Path, overrides: Sequence[str] = (), *,
                 strict: bool = False) -> Path:
    """``rolls labels`` of ``bags`` into the cache folder ``out``, with the
    :class:`~rolls_core.data.LabelsConfig` defaults plus ``overrides`` (``key.path=value``).

    An existing cache made from the same bags and config is reused as it is (its manifest's key).
    A bag that fails to label is skipped and listed in the manifest, as ``rolls labels`` does;
    ``strict``: raise :class:`~rolls_core.errors.RollsError` naming the failed bags instead.
    Returns ``out``.
    """
    from .config import load_config
    from .data import LabelsConfig, build_cache
    from .errors import RollsError

    man = build_cache(list(bags), out, load_config(LabelsConfig, None, list(overrides)), progress=False)
    failed = [b for b in man["bags"] if b.get("status") == "failed"]
    if strict and failed:
        raise RollsError(f"{out}: {len(failed)} bag(s) failed to label: "
                         + "; ".join(f"{b['path']}: {b.get('error')}" for b in failed))
    return Path(out)


def run_dir_for(work: str | Path, name: str, config: str | Path, overrides: Sequence[str],
                parents: list | None = None) -> Path:
    """``work/runs/<name>-<10 hex digits>``: the hash of the training config resolved from the YAML
    ``config`` plus ``overrides``, leaving out ``max_steps``.

    So a changed setting (data, ``init_from``, sizes, options, seed) names another run, an unchanged
    one names the same run, and a larger budget resumes that run instead of starting another.
    ``parents``: what else the run depends on (e.g. the hashes and step budgets of the runs it
    starts from), hashed together with the config when given.
    """
    from .config import config_hash, to_dict
    from .train import load_train_config

    cfg = to_dict(load_train_config(config, list(overrides)))
    cfg.pop("max_steps", None)
    key = cfg if parents is None else {"config": cfg, "parents": parents}
    return Path(work) / "runs" / f"{name}-{config_hash(key)[:10]}"


def steps_done(run: str | Path) -> int:
    """Optimizer steps in ``run/last.pt``; -1 when the run holds no checkpoint."""
    from .checkpoint import load
    from .train.loop import CHECKPOINT

    last = Path(run) / CHECKPOINT
    return int(load(last).training.get("step", 0)) if last.exists() else -1


def train_or_resume(config: str | Path, run: str | Path, overrides: Sequence[str], budget: int | None = None, *,
                    subprocess_threads: int | None = None, log: Log = _stderr) -> Path:
    """Train the YAML ``config`` plus ``overrides`` into the run folder ``run`` (``last.pt``, ...).

    ``budget``: optimizer steps (passed on as ``max_steps``); the run is reused as it is when its
    ``last.pt`` reached them, resumed when it holds fewer steps, started when it holds none.
    ``None``: the config's own end (``epochs``, ``max_steps``); an existing run is resumed and the
    loop stops at once when it is already there.

    ``subprocess_threads``: train with ``rolls train`` in a child process limited to that many
    OpenMP threads, its output in ``<run>.log`` beside ``run`` (several runs at a time, from
    threads); raises ``RuntimeError`` with the end of that output when it fails. Otherwise the
    run trains in this process. Returns ``run``.
    """
    run = Path(run)
    done = steps_done(run)
    if budget is not None and done >= budget:
        log(f"reusing {run.name} ({done} steps)")
        return run
    overrides = [*overrides, *([f"max_steps={budget}"] if budget is not None else [])]
    resume = done >= 0
    t0 = time.perf_counter()
    log(f"{'resuming' if resume else 'training'} {run.name}" + (f" to {budget} steps" if budget is not None else ""))
    if subprocess_threads is None:
        from .train import load_train_config, train

        train(load_train_config(config, overrides), run, resume=resume)
    else:
        from .atomic import atomic_file

        cmd = [sys.executable, "-m", "rolls_core.cli", "train", "--config", str(config), "--out", str(run),
               *(["--resume"] if resume else []), *overrides]
        env = {**os.environ, "OMP_NUM_THREADS": str(subprocess_threads)}
        res = subprocess.run(cmd, env=env, capture_output=True, text=True)
        log_file = run.parent / f"{run.name}.log"
        with atomic_file(log_file, "w") as f:
            f.write(res.stdout + res.stderr)
        if res.returncode != 0:
            raise RuntimeError(f"{run.name}: rolls train failed ({res.returncode}); see {log_file}:\n"
                               + res.stderr[-2000:])
    log(f"{run.name}: {time.perf_counter() - t0:.0f} s")
    return run
