"""Run log: ``metrics.jsonl`` (one JSON object per line) and ``loss_curves.png``.

Rows: ``{"kind": "train", "step", "epoch", "lr", "loss", <terms>, "steps_per_s"}`` every
``log_every`` steps; ``{"kind": "epoch", "step", "epoch", "train": {means}, "val": {figures},
"seconds"}`` after each epoch. The history also lives in the checkpoint, so ``--resume``
rewrites ``metrics.jsonl`` to exactly the rows up to the checkpoint before appending.
"""
from __future__ import annotations

import json
from pathlib import Path

import yaml

from ..atomic import atomic_path
from ..config import to_dict

METRICS = "metrics.jsonl"
PLOT = "loss_curves.png"


def _replace(path: Path, write) -> None:
    """Write through ``write(tmp_path)`` then rename over ``path`` (no half-written file)."""
    with atomic_path(path) as tmp:
        write(tmp)


class RunLog:
    """History rows in memory; on rank 0 (``enabled``) also on disk under ``out``."""

    def __init__(self, out: Path, history: list[dict], enabled: bool = True):
        self.out, self.history, self.enabled = Path(out), list(history), enabled
        if enabled:
            self.out.mkdir(parents=True, exist_ok=True)
            text = "".join(json.dumps(r) + "\n" for r in self.history)
            _replace(self.out / METRICS, lambda p: p.write_text(text))

    def write_config(self, cfg) -> None:
        """The resolved config (defaults and overrides filled in) as ``config.yaml``."""
        text = yaml.safe_dump(to_dict(cfg), sort_keys=False)
        _replace(self.out / "config.yaml", lambda p: p.write_text(text))

    def add(self, row: dict) -> None:
        self.history.append(row)
        if self.enabled:
            with open(self.out / METRICS, "a") as f:
                f.write(json.dumps(row) + "\n")

    def plot(self) -> Path:
        """Loss terms of the training rows against step (log scale), the validation loss terms
        per epoch on the same axes, and the validation figures in a second panel."""
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        train = [r for r in self.history if r["kind"] == "train"]
        epochs = [r for r in self.history if r["kind"] == "epoch" and r.get("val")]
        fig = Figure(figsize=(11, 4.2), dpi=100)
        FigureCanvasAgg(fig)
        ax, ax2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
        skip = {"kind", "step", "epoch", "lr", "steps_per_s"}
        terms = [k for k in (train[0] if train else {}) if k not in skip]
        for i, k in enumerate(terms):
            color = f"C{i}"
            ax.plot([r["step"] for r in train], [r[k] for r in train], color=color, lw=1.2, label=f"train {k}")
            pts = [(r["step"], r["val"][k]) for r in epochs if k in r["val"]]
            if pts:
                ax.plot(*zip(*pts), "o--", color=color, ms=4, lw=0.8, label=f"val {k}")
        ax.set_xlabel("optimizer step")
        ax.set_ylabel("loss")
        if train and all(r[k] > 0 for r in train for k in terms):
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        ax.set_title("loss terms")
        figures = [k for k in (epochs[-1]["val"] if epochs else {}) if k not in terms]
        ax3 = ax2.twinx()  # errors in metres on the right, ratios (accuracy, IoU) on the left
        for i, k in enumerate(figures):
            a = ax3 if k.endswith("_mae") else ax2
            a.plot([r["step"] for r in epochs], [r["val"].get(k, float("nan")) for r in epochs],
                   "s--" if a is ax3 else "o-", color=f"C{i}", ms=4, label=k)
        ax2.set_xlabel("optimizer step")
        ax2.set_ylabel("ratio")
        ax2.set_ylim(0.0, 1.0)
        ax3.set_ylabel("error (m)")
        ax2.set_title("validation (held-out frames)")
        ax2.grid(alpha=0.3)
        if figures:
            h2, l2 = ax2.get_legend_handles_labels()
            h3, l3 = ax3.get_legend_handles_labels()
            ax2.legend(h2 + h3, l2 + l3, fontsize=7)
        fig.tight_layout()
        path = self.out / PLOT
        _replace(path, lambda p: fig.savefig(p, format="png"))
        return path
