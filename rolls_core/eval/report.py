"""``metrics.json`` and the tables of ``report.md``, from per-sequence results.

Results are ``{"sequences": {seq: {method: {"CD", "NFCD", "AR", "L2", ...}}}, "mean": {method:
{...}}}``: a sequence's numbers are :meth:`~rolls_core.eval.metrics.FrameMetrics.summary`
(frame means), the mean is over sequences (each weighs one). The table has methods as rows
(the paper's labels and order), sequences x metrics as columns, and the best (lowest) value of
each column in bold (the highest for :data:`HIGHER_IS_BETTER` metrics such as IoU); NaN
prints as ``-``. :func:`metric_table` is the navigation table (methods x metrics, one group),
:func:`losses` says in words where a learned model scores worse than ``ground_prior`` or
``raw_radar_smear``. Rows run: the paper's methods, other models, the reference rows, the
models' no-input rows.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from ..errors import RollsError
from ..atomic import atomic_file
from .baselines import METHODS, NO_INPUT, REFERENCES
from .metrics import DEPTH_METRICS, average_sequences
from .navigation import LOWER_IS_BETTER, NAV_METRICS

# Metrics where the best value is the highest (bold = max); all others bold the lowest.
HIGHER_IS_BETTER = ("IoU", "mIoU", "obs_gt_iou") + tuple(k for k in NAV_METRICS if k not in LOWER_IS_BETTER)
# the reference rows a learned model is held against in the report's plain-words lines
HELD_AGAINST = ("ground_prior", "raw_radar_smear")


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
    """The paper's rows, other models, the reference rows, then the models' no-input rows."""
    known = [m for m in METHODS if m in names]
    refs = [m for m in REFERENCES if m in names and m not in METHODS]
    no_input = sorted(n for n in names if n.endswith(NO_INPUT))
    return known + sorted(n for n in names if n not in known + refs + no_input) + refs + no_input


def _label(m: str) -> str:
    if m.endswith(NO_INPUT):
        return f"{_label(m[:-len(NO_INPUT)])} (no input)"
    return METHODS[m].label if m in METHODS else REFERENCES[m][0] if m in REFERENCES else m


def _best(values: list[float], metric: str) -> float | None:
    finite = [v for v in values if math.isfinite(v)]
    return ((max if metric in HIGHER_IS_BETTER else min)(finite)) if finite else None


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
    best = [_best([values[m][c] for m in methods], columns[c][1]) for c in range(len(columns))]
    lines = ["| Method | " + " | ".join(f"{g} {k}" for g, k in columns) + " |",
             "|---|" + "---|" * len(columns)]
    for m in methods:
        cells = []
        for c, v in enumerate(values[m]):
            s = _fmt(v, digits)
            cells.append(f"**{s}**" if best[c] is not None and v == best[c] else s)
        lines.append(f"| {_label(m)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def metric_table(by_method: dict[str, dict], metrics=NAV_METRICS, digits: int = 3) -> str:
    """Markdown table with one row per method (``by_method``: ``{method: {metric: value}}``, e.g.
    ``results["mean"]``) and one column per metric, the best of each column in bold."""
    methods = _ordered_methods(by_method)
    values = {m: [by_method[m].get(k, math.nan) for k in metrics] for m in methods}
    best = [_best([values[m][c] for m in methods], k) for c, k in enumerate(metrics)]
    lines = ["| Method | " + " | ".join(metrics) + " |", "|---|" + "---|" * len(metrics)]
    for m in methods:
        cells = [(f"**{_fmt(v, digits)}**" if best[c] is not None and v == best[c] else _fmt(v, digits))
                 for c, v in enumerate(values[m])]
        lines.append(f"| {_label(m)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def losses(by_method: dict[str, dict], learned: list[str], metrics=NAV_METRICS,
           against=HELD_AGAINST) -> list[str]:
    """One plain line per metric: which of the ``learned`` methods score worse than a reference
    row of ``against`` there (``by_method`` as in :func:`metric_table`; NaN compares as nothing)."""
    lines = []
    for k in metrics:
        lost = []
        for m in learned:
            v = by_method.get(m, {}).get(k, math.nan)
            worse = [(r, by_method[r][k]) for r in against if r in by_method and math.isfinite(v)
                     and math.isfinite(by_method[r].get(k, math.nan))
                     and (v < by_method[r][k] if k in HIGHER_IS_BETTER else v > by_method[r][k])]
            if worse:
                lost.append(f"`{m}` ({v:.3f}) loses to " + " and ".join(f"`{r}` ({x:.3f})" for r, x in worse))
        refs = " or ".join(f"`{r}`" for r in against)
        lines.append(f"- {k}: " + ("; ".join(lost) if lost else f"no learned model loses to {refs}"))
    return lines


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


def read_metrics_json(path: str | Path) -> dict:
    """A ``metrics.json`` back as :func:`write_metrics_json` had it: the ``null`` metric values of
    ``mean``, ``sequences`` and ``by_radar_keep`` are NaN again (a ratio with an empty
    denominator), so the tables and statistics read them as numbers."""
    def nan(o):
        if isinstance(o, dict):
            return {k: nan(v) for k, v in o.items()}
        return math.nan if o is None else o

    results = json.loads(Path(path).read_text())
    for r in (results, *(results.get("by_radar_keep") or {}).values()):
        for key in ("mean", "sequences"):
            if isinstance(r.get(key), dict):
                r[key] = nan(r[key])
    return results
