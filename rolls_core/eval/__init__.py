"""Evaluation (DESIGN.md section 6): the UnO / 4D-Occ protocol.

- :mod:`.render`: rendered depth from an occupancy grid along the evaluation LiDAR rays.
- :mod:`.metrics`: CD, NFCD, L2, AR, occupancy IoU, per-class IoU / mIoU, per-sequence means.
- :mod:`.baselines`: the method registry of the paper's tables and the ``raw_radar`` baseline.
- :mod:`.figures`: BEV / side-slice images and the per-method panel figure (matplotlib Agg).
- :mod:`.report`: ``metrics.json`` and the paper-layout Markdown table; :mod:`.atomic` writes.
- :mod:`.render_speed`: ``python -m rolls_core.eval.render_speed`` times the renderer.

Submodules are imported explicitly (``from rolls_core.eval.metrics import ...``) so that
importing the package does not pull in matplotlib.
"""
