"""Step time of params/train_stage1_temporal.yaml at batch 8 on CPU, k_max 1 against 5, on a
small simulated cache (urban, 16 LiDAR frames): data time per item and training seconds per step.

    python scripts/measure_temporal_train.py [WORKDIR]
"""
import shutil
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))  # test/simdata.py
import numpy as np
from rolls_core.config import from_dict
from rolls_core.data import LabelsConfig, build_cache
from rolls_core.data.dataset import RollsDataset, AugmentConfig
from rolls_core.data.temporal import TemporalConfig
from rolls_core.sim import simulate_bag
from rolls_core.train import load_train_config, train
from simdata import small_config
root = Path(sys.argv[1] if len(sys.argv) > 1 else '/tmp/rolls_temporal_steptime'); shutil.rmtree(root, ignore_errors=True); root.mkdir()
simulate_bag(small_config('urban', frames=16), root / 'bag', progress=False)
build_cache([root / 'bag'], root / 'cache', from_dict(LabelsConfig, {'data': {'label_rays': 4096}}), progress=False, log=lambda m: None)
aug = AugmentConfig(keep_min=0.05, power_offset_db=6, elevation_noise_deg=3)
for k in (1, 5):
    ds = RollsDataset(root / 'cache', augment=aug, resample_queries=True, temporal=TemporalConfig(k_max=k, odom_dropout=0.3))
    t0 = time.perf_counter(); n = 0
    for _ in range(2):
        for i in range(len(ds)):
            ds[i]; n += 1
    item = (time.perf_counter() - t0) / n
    cfg = load_train_config(REPO / 'params' / 'train_stage1_temporal.yaml', [
        f'data.cache=[{root / "cache"}]', 'data.val_fraction=0', 'batch_size=8', 'max_steps=8', 'epochs=4',
        'num_workers=0', 'device=cpu', 'threads=2', 'log_every=1', 'progress=false',
        f'data.temporal.k_max={k}', f'model.age_feature={"true" if k > 1 else "false"}'])
    run = train(cfg, root / f'run_k{k}')
    rows = [r for r in run.history if r['kind'] == 'train']
    print(f'k_max {k}: {len(ds)} frames, {item * 1e3:.1f} ms per item (data), '
          f'train {1 / np.median([r["steps_per_s"] for r in rows[2:]]):.2f} s per step (steps/s row median)', flush=True)
