"""Report figures (matplotlib, Agg backend, PNG bytes written atomically).

- :func:`training_curves`: one variant's ``metrics.jsonl``: loss terms, learned task weights
  g1 / g2, PAC-alpha over training steps, and the validation metrics per epoch;
- :func:`ablation_chart`: one bar group per metric column of a table (mean, std error bars over
  seeds), the paper's value for the matching row drawn as a marker, labelled as quoted (UCL 2019);
- :func:`qualitative_grid`: input, ground-truth depth, baseline depth, SoftEnNet depth and lumen
  overlay for a few test frames, from numpy arrays (see :mod:`softennet.report.qualitative`).
"""
from __future__ import annotations

import io
from pathlib import Path
from typing import Optional

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from softennet.metric_registry import CURVE_METRICS  # noqa: E402
from softennet.report.aggregate import Table  # noqa: E402
from softennet.report.files import atomic_write_bytes  # noqa: E402

LOSS_KEYS = ("total", "depth", "lumen", "photometric", "consistency", "smoothness")  # train lines' loss terms


def _save(fig, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return atomic_write_bytes(Path(path), buf.getvalue())


def training_curves(history: list[dict], title: str, path: Path, pathways: bool = True) -> Optional[Path]:
    """Plot one run's training history; returns ``path``, or ``None`` when it has no training lines.

    ``pathways``: whether the network has TFG pathways (without, PAC-alpha is logged but unused)."""
    train = [r for r in history if r.get("kind") == "train" and "step" in r]
    val = [r for r in history if r.get("kind") == "val"]
    if not train:
        return None
    steps = np.array([r["step"] for r in train], dtype=float)
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.4))
    ax = axes[0]
    for key in LOSS_KEYS:
        ys = [r.get(key) for r in train]
        if any(y is not None for y in ys):
            ax.plot(steps, [np.nan if y is None else y for y in ys], label=key, lw=1.2)
    positive = [y for line in ax.lines for y in line.get_ydata() if np.isfinite(y)]
    if positive and min(positive) > 0:
        ax.set_yscale("log")  # the terms differ by orders of magnitude (smoothness ~1e-3)
    ax.set(title="losses", xlabel="step")
    ax.legend(fontsize=7)
    ax = axes[1]
    for key in ("g1", "g2"):
        ys = [r.get(key) for r in train]
        if any(y is not None for y in ys):
            ax.plot(steps, [np.nan if y is None else y for y in ys], label=f"{key} ({'depth' if key == 'g1' else 'lumen'})")
    if ax.lines:
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "none learned\n(fixed weights or one task)", ha="center", va="center",
                transform=ax.transAxes)
    ax.set(title="learned task weights g", xlabel="step")
    ax = axes[2]
    alpha = [r.get("alpha") for r in train]
    if pathways and any(a is not None and a > 0 for a in alpha):
        ax.plot(steps, [np.nan if a is None else a for a in alpha], color="tab:purple")
        ax.set_yscale("log")
    else:
        ax.text(0.5, 0.5, "no pathways: PAC-alpha unused", ha="center", va="center", transform=ax.transAxes)
    ax.set(title="PAC-alpha", xlabel="step")
    ax = axes[3]
    epochs = [r.get("epoch", i) for i, r in enumerate(val)]
    for key in CURVE_METRICS:
        ys = [r.get(key) for r in val]
        if any(isinstance(y, (int, float)) for y in ys):
            ax.plot(epochs, [y if isinstance(y, (int, float)) else np.nan for y in ys], marker="o", ms=3, label=key)
    if ax.lines:
        ax.legend(fontsize=7)
    ax.set(title="validation", xlabel="epoch")
    if len(set(epochs)) <= 12:
        ax.set_xticks(sorted(set(epochs)))
        ax.set_xlim(min(epochs, default=0) - 0.5, max(epochs, default=0) + 0.5)
    for ax in axes[:3]:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.suptitle(title, y=1.04)
    return _save(fig, path)


def ablation_chart(table: Table, path: Path, reference: Optional[dict] = None) -> Optional[Path]:
    """Bars of each of our variants per metric column; ``None`` when no variant has a value.

    ``reference``: paper row name -> metrics, to mark the paper's value for rows with a ``paper_row``.
    """
    cols = [c for c in table.columns if any(r.cells[c.key].mean is not None for r in table.rows)]
    if not cols:
        return None
    labels = [r.display for r in table.rows]
    x = np.arange(len(labels))
    fig, axes = plt.subplots(1, len(cols), figsize=(max(3.2 * len(cols), 6), 3.8), squeeze=False)
    quoted_drawn = False
    for ax, col in zip(axes[0], cols):
        means = [r.cells[col.key].mean for r in table.rows]
        stds = [r.cells[col.key].std or 0.0 for r in table.rows]
        heights = [np.nan if m is None else m for m in means]
        colors = ["tab:green" if r.cells[col.key].mark == "best" else
                  "tab:olive" if r.cells[col.key].mark == "second" else "tab:gray" for r in table.rows]
        ax.bar(x, heights, yerr=stds, color=colors, capsize=3)
        for i, m in enumerate(means):
            if m is None:
                ax.text(x[i], 0, "–", ha="center", va="bottom")
        if reference:
            for i, row in enumerate(table.rows):
                value = (reference.get(row.paper_row or "") or {}).get(col.key)
                if value is not None:
                    ax.plot(x[i], value, marker="x", color="black", ms=8, ls="none",
                            label=None if quoted_drawn else f"paper, {table.reference_data} (quoted)")
                    quoted_drawn = True
        ax.set_title(col.header())
        ax.set_xticks(x)
        ax.set_xticklabels(labels, rotation=35, ha="right", fontsize=8)
    if quoted_drawn:
        fig.legend(loc="upper right", bbox_to_anchor=(1.0, 1.12), fontsize=8)
    fig.suptitle(f"{table.title} ({table.data_label or 'ours'}; best green, second olive)", y=1.06)
    return _save(fig, path)


def qualitative_grid(samples: list[dict], path: Path, title: str = "") -> Path:
    """Draw the qualitative grid. Each sample is a dict of numpy arrays: ``image (H, W, 3)`` in
    [0, 1], ``depth (H, W)`` cm (SoftEnNet), ``lumen (H, W)`` lumen probability, and optional
    ``gt_depth (H, W)`` and ``baseline_depth (H, W)`` cm. One row per sample."""
    if not samples:
        raise ValueError("qualitative_grid: no samples")
    columns = [("image", "input")]
    if any(s.get("gt_depth") is not None for s in samples):
        columns.append(("gt_depth", "ground-truth depth"))
    if any(s.get("baseline_depth") is not None for s in samples):
        columns.append(("baseline_depth", "baseline depth"))
    columns += [("depth", "SoftEnNet depth"), ("lumen", "SoftEnNet lumen overlay")]
    fig, axes = plt.subplots(len(samples), len(columns), figsize=(2.4 * len(columns), 2.4 * len(samples)),
                             squeeze=False)
    for i, s in enumerate(samples):
        depths = [s[k] for k in ("gt_depth", "baseline_depth", "depth") if s.get(k) is not None]
        vmax = float(max(np.nanmax(d) for d in depths))
        for j, (key, name) in enumerate(columns):
            ax = axes[i, j]
            ax.set_axis_off()
            if i == 0:
                ax.set_title(name, fontsize=9)
            if key == "image":
                ax.imshow(np.clip(s["image"], 0, 1))
            elif key == "lumen":
                ax.imshow(np.clip(s["image"], 0, 1))
                mask = np.ma.masked_less(s["lumen"], 0.5)
                ax.imshow(mask, cmap="autumn", alpha=0.55, vmin=0, vmax=1)
            elif s.get(key) is not None:
                ax.imshow(s[key], cmap="magma_r", vmin=0, vmax=vmax)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)
