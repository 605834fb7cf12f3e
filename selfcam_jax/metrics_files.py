"""A training run's per-epoch record: ``metrics.csv``, ``metrics.json`` and
``curves.png`` (loss and accuracy by epoch), rewritten after every epoch."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import jax

from rig.files import atomic_write_bytes, atomic_write_text


def write_metrics(run: Path, history: list[dict]) -> None:
    """metrics.csv, metrics.json and curves.png of every epoch so far."""
    if jax.process_index() != 0 or not history:
        return
    atomic_write_text(run / "metrics.json", json.dumps(history, indent=1) + "\n")
    keys = list(dict.fromkeys(k for row in history for k in row))
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=keys, lineterminator="\n")
    writer.writeheader()
    writer.writerows(history)
    atomic_write_text(run / "metrics.csv", text.getvalue())
    atomic_write_bytes(run / "curves.png", plot_curves(history))


def plot_curves(history: list[dict]) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (loss_ax, acc_ax) = plt.subplots(1, 2, figsize=(10, 4))
    for stage, style in (("saliency", "--"), ("action", "-")):
        rows = [r for r in history if r["stage"] == stage]
        if not rows:
            continue
        epochs = [r["epoch"] for r in rows]
        loss_ax.plot(epochs, [r["train_loss"] for r in rows], style, label=f"{stage} train")
        loss_ax.plot(epochs, [r["val_loss"] for r in rows], style, label=f"{stage} val")
        for key in ("val_model_accuracy", "val_x_accuracy", "val_y_accuracy", "val_mae"):
            if key in rows[0]:
                acc_ax.plot(epochs, [r[key] for r in rows], style, label=f"{stage} {key[4:]}")
    loss_ax.set(xlabel="epoch", ylabel="loss", yscale="log", title="loss")
    acc_ax.set(xlabel="epoch", ylim=(0, 1), title="validation")
    for ax in (loss_ax, acc_ax):
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100)
    plt.close(fig)
    return buffer.getvalue()
