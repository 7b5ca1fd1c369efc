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
