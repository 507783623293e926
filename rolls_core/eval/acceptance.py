"""The acceptance checks of a learned model, as a machine-readable verdict of ``rolls eval``.

Each criterion (:data:`CRITERIA`) compares one navigation metric of the model (mean over
sequences, :mod:`rolls_core.eval.navigation`) with a threshold: a fixed number, or a factor
times a reference row measured in the same run (``best``: the best of several rows, the highest
for a higher-is-better metric, the lowest otherwise; ``{model}_no_input`` stands for the model's
own row on an empty scan):

- ``obs_iou`` >= 1.5x the best of ``all_occupied``, ``ground_prior``, ``raw_radar_smear``;
- ``obs_iou`` >= 1.5x the model's own ``_no_input`` row;
- ``obs_free_called_occupied`` <= 0.15; ``ece`` <= 0.1;
- ``height_mae`` <= 0.7x ``ground_prior``'s;
- ``bev_obstacle_f1`` >= 1.5x ``raw_radar_smear``'s;
- ``bev_free_recall`` >= 0.7; ``bev_obstacle_called_free`` <= 0.1.

``metrics.json["acceptance"]`` = ``{model: {"passed": bool | None, "criteria": {criterion:
{"metric", "op" (">=" / "<="), "value", "threshold", "factor", "reference", "reference_value",
"passed"}}}}``; ``reference`` / ``factor`` / ``reference_value`` are null for a fixed threshold.
A criterion whose value or reference is missing or NaN has ``passed`` null (not measurable); a
model passes when every criterion passes, fails when one fails, else null.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .baselines import NO_INPUT

SELF_NO_INPUT = "{model}" + NO_INPUT  # a reference that names the model's own no-input row


@dataclass(frozen=True)
class Criterion:
    """``metric op threshold``, the threshold ``fixed`` or ``factor`` x the best of ``references``."""

    name: str
    metric: str
    op: str  # ">=" | "<="
    fixed: float | None = None
    factor: float | None = None
    references: tuple[str, ...] = ()


CRITERIA = (
    Criterion("obs_iou_vs_references", "obs_iou", ">=", factor=1.5,
              references=("all_occupied", "ground_prior", "raw_radar_smear")),
    Criterion("obs_iou_vs_no_input", "obs_iou", ">=", factor=1.5, references=(SELF_NO_INPUT,)),
    Criterion("obs_free_called_occupied", "obs_free_called_occupied", "<=", fixed=0.15),
    Criterion("ece", "ece", "<=", fixed=0.1),
    Criterion("height_mae_vs_ground_prior", "height_mae", "<=", factor=0.7, references=("ground_prior",)),
    Criterion("bev_obstacle_f1_vs_raw_radar_smear", "bev_obstacle_f1", ">=", factor=1.5,
              references=("raw_radar_smear",)),
    Criterion("bev_free_recall", "bev_free_recall", ">=", fixed=0.7),
    Criterion("bev_obstacle_called_free", "bev_obstacle_called_free", "<=", fixed=0.1),
)


def _number(x) -> float:
    return float(x) if isinstance(x, (int, float)) and math.isfinite(x) else math.nan


def check(criterion: Criterion, model: str, mean: dict[str, dict]) -> dict:
    """One criterion of ``model`` over ``mean`` (``{row: {metric: value}}``, e.g. ``results["mean"]``)."""
    c = criterion
    value = _number(mean.get(model, {}).get(c.metric))
    reference = ref_value = None
    if c.fixed is not None:
        threshold = c.fixed
    else:
        rows = [r.format(model=model) for r in c.references]
        found = [(r, _number(mean.get(r, {}).get(c.metric))) for r in rows]
        found = [(r, v) for r, v in found if math.isfinite(v)]
        if found:  # the strongest reference: the highest where the model must be higher, else the lowest
            reference, ref_value = (max if c.op == ">=" else min)(found, key=lambda rv: rv[1])
        else:
            reference = rows[0] if len(rows) == 1 else None
        threshold = c.factor * ref_value if ref_value is not None else math.nan
    passed = None
    if math.isfinite(value) and math.isfinite(threshold):
        passed = bool(value >= threshold if c.op == ">=" else value <= threshold)
    return {"metric": c.metric, "op": c.op, "value": value, "threshold": threshold, "factor": c.factor,
            "reference": reference, "reference_value": ref_value, "passed": passed}


def acceptance(mean: dict[str, dict], models, criteria=CRITERIA) -> dict:
    """``{model: {"passed", "criteria": {name: check(...)}}}`` for each of ``models`` (module docstring)."""
    out = {}
    for model in models:
        checks = {c.name: check(c, model, mean) for c in criteria}
        verdicts = [v["passed"] for v in checks.values()]
        passed = False if False in verdicts else (True if all(v is True for v in verdicts) else None)
        out[model] = {"passed": passed, "criteria": checks}
    return out


def _fmt(x) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.3f}"


def acceptance_markdown(block: dict, title: str = "## Acceptance") -> str:
    """The ``acceptance`` block as a Markdown table: one row per model and criterion."""
    if not block:
        return ""
    lines = [title, "", "Each learned model against the acceptance criteria (mean over sequences; a ratio is to a "
             "row measured in this run; `-`: not measurable).", "",
             "| Model | Criterion | Value | Threshold | Reference | Result |", "|---|---|---|---|---|---|"]
    for model, verdict in block.items():
        for name, c in verdict["criteria"].items():
            ref = (f"{c['factor']:g} x `{c['reference']}` ({_fmt(c['reference_value'])})"
                   if c["factor"] is not None else "fixed")
            result = {True: "PASS", False: "FAIL", None: "-"}[c["passed"]]
            lines.append(f"| `{model}` | {c['metric']} {c['op']} | {_fmt(c['value'])} | {_fmt(c['threshold'])} "
                         f"| {ref} | {result} |")
        overall = {True: "passes every criterion", False: "fails", None: "not measurable on every criterion"}
        lines.append(f"| `{model}` | **overall** | | | | {overall[verdict['passed']]} |")
    return "\n".join(lines) + "\n\n"
