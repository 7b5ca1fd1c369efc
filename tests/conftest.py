"""Shared pytest fixtures."""
import pytest
import torch


@pytest.fixture
def float64():
    """Run a test in float64 (round trips checked to 1e-9), restoring the default dtype after."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def _write_checkpoint(run_dir, cfg, model, which="best", epochs_completed=1, global_step=1):
    """A run directory as the trainer leaves it: ``config.yaml`` and ``checkpoints/<which>.pt`` with
    ``model``'s weights (and an initial task weighting where ``cfg`` has one)."""
    from pathlib import Path

    from softennet.checkpoint import CheckpointMeta, checkpoint_path, save_checkpoint
    from softennet.config import config_hash, dump_yaml
    from softennet.losses import build_weighting

    run_dir = Path(run_dir)
    (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(dump_yaml(cfg))
    weighting = build_weighting(cfg.loss, cfg.model.tasks)
    meta = CheckpointMeta(epochs_completed=epochs_completed, global_step=global_step, best_value=None,
                          best_epoch=epochs_completed - 1, config_hash=config_hash(cfg), camera_model="pinhole",
                          complete=which == "last")
    save_checkpoint(checkpoint_path(run_dir, which), meta, model.state_dict(),
                    weighting.state_dict() if weighting is not None else None)
    return meta


@pytest.fixture(scope="session")
def write_checkpoint():
    """``write_checkpoint(run_dir, cfg, model, which="best", epochs_completed=1, global_step=1)``:
    a run directory with config.yaml and one checkpoint written through softennet.checkpoint."""
    return _write_checkpoint


def _write_frames(run_dir, metrics, seed=0, n_frames=6, sequence="S1"):
    """``run_dir/metrics_frames.csv`` (as the trainer writes it) whose table values are ``metrics``:
    each depth metric the mean of its frames' values (spread around it, differently per ``seed``),
    ``lumen_iou`` (up to 3 decimals) from the frames' summed confusion counts. Returns the path."""
    import csv
    from pathlib import Path

    import numpy as np

    from softennet.metric_registry import LUMEN_COUNTS, frame_columns

    rng = np.random.default_rng(seed)
    rows = [{"sequence": sequence, "index": i} for i in range(n_frames)]
    offsets = np.linspace(-1.0, 1.0, n_frames)  # sums to 0: the mean stays the value
    for name in (n for n in frame_columns("depth") if n in metrics):
        value = float(metrics[name])
        spread = 0.2 * (min(value, 1 - value) if 0 < value < 1 else abs(value))
        for row, e in zip(rows, rng.permutation(offsets)):
            row[name] = repr(value + spread * float(e))
    if "lumen_iou" in metrics:
        total = 6000
        tp = round(float(metrics["lumen_iou"]) * total)
        weights = rng.permutation(np.arange(1, n_frames + 1))

        def split(count):
            parts = [int(count * w) // int(weights.sum()) for w in weights]
            parts[0] += count - sum(parts)
            return parts

        counts = dict(zip(LUMEN_COUNTS[:3], (split(tp), split((total - tp) // 2), split(total - tp - (total - tp) // 2))))
        counts[LUMEN_COUNTS[3]] = [2000 - sum(c[i] for c in counts.values()) for i in range(n_frames)]
        for i, row in enumerate(rows):
            row.update({name: counts[name][i] for name in LUMEN_COUNTS})
    path = Path(run_dir) / "metrics_frames.csv"
    names = list(dict.fromkeys(k for row in rows for k in row))
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=names)
        writer.writeheader()
        writer.writerows(rows)
    return path


@pytest.fixture(scope="session")
def write_frames():
    """``write_frames(run_dir, metrics, seed=0, n_frames=6)``: a ``metrics_frames.csv`` whose table
    values (depth: mean over frames; lumen_iou: from summed counts) are ``metrics``."""
    return _write_frames
