"""``metrics.json`` and the paper-layout table of ``report.md`` (issue 7), from per-sequence results.

Results are ``{"sequences": {seq: {method: {"CD", "NFCD", "AR", "L2", ...}}}, "mean": {method:
{...}}}``: a sequence's numbers are :meth:`~rolls_core.eval.metrics.FrameMetrics.summary`
(frame means), the mean is over sequences (each weighs one). The table has methods as rows
(the paper's labels and order), sequences x metrics as columns, and the best (lowest) value of
each column in bold (the highest for :data:`HIGHER_IS_BETTER` metrics such as IoU); NaN
prints as ``-``.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from ..errors import RollsError
from .atomic import atomic_file
from .baselines import METHODS
from .metrics import DEPTH_METRICS, average_sequences

# Metrics where the best value is the highest (bold = max); all others bold the lowest.
HIGHER_IS_BETTER = ("IoU", "mIoU")


def build_results(per_sequence: dict[str, dict[str, dict]], metrics=DEPTH_METRICS) -> dict:
    """``{"sequences": per_sequence, "mean": {method: average_sequences(...)}}``.

    Args:
        per_sequence: ``{sequence: {method: summary dict}}``.
    """
    methods: list[str] = []
    for by_method in per_sequence.values():
        methods += [m for m in by_method if m not in methods]
    mean = {m: average_sequences({s: v[m] for s, v in per_sequence.items() if m in v}, metrics) for m in methods}
    return {"sequences": per_sequence, "mean": mean}


def _ordered_methods(names) -> list[str]:
    known = [m for m in METHODS if m in names]
    return known + sorted(n for n in names if n not in METHODS)


def _fmt(v: float, digits: int) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def markdown_table(results: dict, metrics=DEPTH_METRICS, digits: int = 3) -> str:
    """The paper-layout Markdown table of ``results`` (see module docstring); the last column
    group is the mean over sequences."""
    if "sequences" not in results or "mean" not in results:
        raise RollsError("report: results need 'sequences' and 'mean' keys")
    groups = [(seq, by_method) for seq, by_method in results["sequences"].items()] + [("mean", results["mean"])]
    methods = _ordered_methods({m for _, by_method in groups for m in by_method})
    columns = [(g, k) for g, _ in groups for k in metrics]
    values = {m: [dict(groups)[g].get(m, {}).get(k, math.nan) for g, k in columns] for m in methods}
    best = []
    for c in range(len(columns)):
        finite = [values[m][c] for m in methods if math.isfinite(values[m][c])]
        pick = max if columns[c][1] in HIGHER_IS_BETTER else min
        best.append(pick(finite) if finite else None)
    lines = ["| Method | " + " | ".join(f"{g} {k}" for g, k in columns) + " |",
             "|---|" + "---|" * len(columns)]
    for m in methods:
        label = METHODS[m].label if m in METHODS else m
        cells = []
        for c, v in enumerate(values[m]):
            s = _fmt(v, digits)
            cells.append(f"**{s}**" if best[c] is not None and v == best[c] else s)
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (temp file + rename)."""
    with atomic_file(path, "w") as f:
        f.write(text)
    return Path(path)


def write_metrics_json(path: str | Path, results: dict) -> Path:
    """``metrics.json``: ``results`` with NaN written as ``null`` (strict JSON)."""
    def clean(o):
        if isinstance(o, dict):
            return {str(k): clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if isinstance(o, float) and not math.isfinite(o):
            return None
        return o

    return write_atomic(path, json.dumps(clean(results), indent=2, sort_keys=False, allow_nan=False) + "\n")
