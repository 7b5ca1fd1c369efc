"""Run checkpoints: the metadata round trip, load_run on a toy run, errors that name the file."""
import shutil

import pytest
import torch
from torch import nn

from softennet.checkpoint import (FORMAT, Checkpoint, CheckpointError, CheckpointMeta, checkpoint_path, load_run,
                                  load_weights, read_checkpoint, save_checkpoint)
from softennet.config import config_hash, dump_yaml
from softennet.errors import DataError, UserError
from softennet.losses import TaskWeighting
from softennet.nets.softennet import SoftEnNet

META = CheckpointMeta(epochs_completed=3, global_step=42, best_value=0.25, best_epoch=2, config_hash="abc123def456",
                      camera_model="double_sphere", complete=False, wall_s=12.5)


def test_meta_round_trips_through_a_dict_and_a_file(tmp_path):
    assert CheckpointMeta.from_dict(META.to_dict(), tmp_path / "x.pt") == META
    torch.manual_seed(0)
    net, weighting = nn.Linear(3, 2), TaskWeighting(rho_clamp=2.0)
    with torch.no_grad():
        weighting.rho.copy_(torch.tensor([0.3, -0.2]))
    training = {"step_in_epoch": 5, "jsonl_lines": 7, "rng": {"torch": torch.get_rng_state()}}
    path = tmp_path / "checkpoints" / "last.pt"
    path.parent.mkdir()
    save_checkpoint(path, META, net.state_dict(), weighting.state_dict(), training)
    ckpt = read_checkpoint(path)
    assert ckpt.path == path and ckpt.meta == META
    assert ckpt.training["step_in_epoch"] == 5 and ckpt.training["jsonl_lines"] == 7
    assert torch.equal(ckpt.training["rng"]["torch"], training["rng"]["torch"])
    other, other_w = nn.Linear(3, 2), TaskWeighting(rho_clamp=2.0)
    load_weights(ckpt, other, other_w)
    for key, value in net.state_dict().items():
        assert torch.equal(other.state_dict()[key], value), key
    assert other_w.rho.tolist() == pytest.approx([0.3, -0.2])
    assert torch.load(path, weights_only=True)["format"] == FORMAT
    assert not list(path.parent.glob(".*"))  # the atomic write left no temp file


def test_meta_with_missing_or_unknown_keys_names_the_file_and_keys(tmp_path):
    data = META.to_dict()
    del data["global_step"]
    data["epoch"] = 3
    with pytest.raises(CheckpointError, match=r"x\.pt: checkpoint metadata: missing keys \['global_step'\], "
                                              r"unknown keys \['epoch'\]"):
        CheckpointMeta.from_dict(data, tmp_path / "x.pt")


def test_flat_layout_of_earlier_checkpoints_is_read(tmp_path):
    net = nn.Linear(2, 2)
    flat = {"model": net.state_dict(), "weighting": None, "epoch": 4, "global_step": 40, "best_value": None,
            "best_epoch": 3, "config_hash": "abc", "camera_model": "pinhole", "optimizer": {"state": {}},
            "scheduler": {}, "scaler": {}, "rng": {}, "step_in_epoch": 2, "data_order": [1, 0],
            "jsonl_lines": 9, "wall_s": 3.0}
    torch.save(flat, tmp_path / "last.pt")
    ckpt = read_checkpoint(tmp_path / "last.pt")
    assert ckpt.meta == CheckpointMeta(epochs_completed=4, global_step=40, best_value=None, best_epoch=3,
                                       config_hash="abc", camera_model="pinhole", complete=False, wall_s=3.0)
    assert ckpt.training["step_in_epoch"] == 2 and ckpt.training["jsonl_lines"] == 9
    del flat["optimizer"]
    flat.update(complete=True)
    torch.save(flat, tmp_path / "best.pt")
    done = read_checkpoint(tmp_path / "best.pt")
    assert done.meta.complete and done.training is None


def test_missing_corrupt_or_foreign_checkpoints_name_the_file(tmp_path):
    ckpts = tmp_path / "checkpoints"
    ckpts.mkdir()
    with pytest.raises(CheckpointError, match=rf"{ckpts / 'best.pt'}: no such checkpoint \(available: none\)"):
        read_checkpoint(ckpts / "best.pt")
    (ckpts / "last.pt").write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match=rf"{ckpts / 'last.pt'}: cannot load checkpoint"):
        read_checkpoint(ckpts / "last.pt")
    with pytest.raises(CheckpointError, match=r"available: last\)"):
        read_checkpoint(ckpts / "best.pt")
    save_checkpoint(ckpts / "best.pt", META, nn.Linear(2, 2).state_dict())
    data = (ckpts / "best.pt").read_bytes()
    (ckpts / "best.pt").write_bytes(data[: len(data) // 2])  # a truncated file
    with pytest.raises(CheckpointError, match=rf"{ckpts / 'best.pt'}: cannot load checkpoint"):
        read_checkpoint(ckpts / "best.pt")
    torch.save({"weights": {}}, ckpts / "best.pt")
    with pytest.raises(CheckpointError, match=r"best\.pt: expected a dict with key 'model'"):
        read_checkpoint(ckpts / "best.pt")
    torch.save({"model": {}, "format": "someone-else/1"}, ckpts / "best.pt")
    with pytest.raises(CheckpointError, match=r"best\.pt: unknown checkpoint format 'someone-else/1'"):
        read_checkpoint(ckpts / "best.pt")
    assert issubclass(CheckpointError, DataError)


def test_weights_that_do_not_fit_name_the_file(tmp_path):
    path = tmp_path / "best.pt"
    save_checkpoint(path, META, nn.Linear(3, 2).state_dict(), None)
    ckpt = read_checkpoint(path)
    with pytest.raises(CheckpointError, match=rf"{path}: weights do not match the configured model"):
        load_weights(ckpt, nn.Linear(4, 2))
    with pytest.raises(CheckpointError, match=rf"{path}: the configuration has learned task weighting but the "
                                              "checkpoint holds none"):
        load_weights(ckpt, nn.Linear(3, 2), TaskWeighting())
    with_w = Checkpoint(path, META, nn.Linear(3, 2).state_dict(), TaskWeighting().state_dict())
    with pytest.raises(CheckpointError, match="has no learned task weighting but the checkpoint holds one"):
        load_weights(with_w, nn.Linear(3, 2), None)


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory, tiny_config, write_checkpoint):
    """A lumen-only network (one encoder: the smallest real model) with best.pt and last.pt."""
    run = tmp_path_factory.mktemp("ckpt") / "run"
    cfg = tiny_config(**{"model.tasks": ["lumen"], "model.pathway": "none"})
    torch.manual_seed(1)
    model = SoftEnNet.from_config(cfg.model)
    meta = write_checkpoint(run, cfg, model, "best", epochs_completed=2, global_step=6)
    write_checkpoint(run, cfg, model, "last", epochs_completed=2, global_step=6)
    return run, cfg, model, meta


def test_load_run_gives_config_model_and_meta(toy_run):
    run, cfg, model, meta = toy_run
    loaded = load_run(run, "best")
    assert config_hash(loaded.config) == config_hash(cfg) and loaded.config.model == cfg.model
    assert loaded.meta == meta and loaded.path == run / "checkpoints" / "best.pt" and loaded.run_dir == run
    assert loaded.weighting is None  # one task: no learned weighting
    assert not loaded.model.training
    state = loaded.model.state_dict()
    assert set(state) == set(model.state_dict())
    for key, value in model.state_dict().items():
        assert torch.equal(state[key], value), key
    image = torch.rand(1, 3, 32, 32)
    model.eval()
    with torch.no_grad():
        torch.testing.assert_close(loaded.model(image)["lumen_logits"], model(image)["lumen_logits"])
    assert load_run(run, "last").path.name == "last.pt"


def test_load_run_errors_name_the_file(toy_run, tmp_path, tiny_config):
    run, _, _, _ = toy_run
    with pytest.raises(CheckpointError, match=rf"{tmp_path / 'nope'}: not a run directory"):
        load_run(tmp_path / "nope")
    with pytest.raises(UserError, match="checkpoint: expected one of best, last, got 'final'"):
        load_run(run, "final")
    with pytest.raises(UserError, match="expected one of best, last"):
        checkpoint_path(run, "latest")
    copy = tmp_path / "copy"
    (copy / "checkpoints").mkdir(parents=True)
    shutil.copy(run / "config.yaml", copy / "config.yaml")
    shutil.copy(run / "checkpoints" / "last.pt", copy / "checkpoints" / "last.pt")
    with pytest.raises(CheckpointError, match=rf"{copy / 'checkpoints' / 'best.pt'}: no such checkpoint "
                                              r"\(available: last\)"):
        load_run(copy, "best")
    (copy / "config.yaml").write_text(dump_yaml(tiny_config(**{"model.tasks": ["depth"], "model.pathway": "none"})))
    with pytest.raises(CheckpointError, match=rf"{copy / 'checkpoints' / 'last.pt'}: weights do not match"):
        load_run(copy, "last")
    (copy / "config.yaml").unlink()
    with pytest.raises(CheckpointError, match=rf"{copy / 'config.yaml'}: missing"):
        load_run(copy, "last")


def test_a_checkpoint_can_name_its_siblings_weights(tmp_path):
    """A finished last.pt whose weights are best.pt's holds none of its own; reading it gives best.pt's
    weights, and a sibling from another step is refused (never the wrong weights silently)."""
    torch.manual_seed(0)
    net, weighting = nn.Linear(3, 2), TaskWeighting()
    ckpts = tmp_path / "checkpoints"
    ckpts.mkdir()
    meta = CheckpointMeta(epochs_completed=2, global_step=6, best_value=None, best_epoch=1, config_hash="abc",
                          camera_model="pinhole", complete=True, wall_s=1.0, precision="bf16")
    save_checkpoint(ckpts / "best.pt", meta, net.state_dict(), weighting.state_dict())
    save_checkpoint(ckpts / "last.pt", meta, None, weights_of="best")
    assert (ckpts / "last.pt").stat().st_size < (ckpts / "best.pt").stat().st_size
    last = read_checkpoint(ckpts / "last.pt")
    assert last.meta == meta and last.meta.precision == "bf16" and last.weights_path == ckpts / "best.pt"
    for key, value in net.state_dict().items():
        assert torch.equal(last.model[key], value), key
    assert torch.equal(last.weighting["rho"], weighting.state_dict()["rho"])
    save_checkpoint(ckpts / "best.pt", CheckpointMeta(**{**meta.to_dict(), "global_step": 4}), net.state_dict(),
                    weighting.state_dict())
    with pytest.raises(CheckpointError, match=r"last\.pt: its weights are in best\.pt, but that file holds the "
                                              r"weights of step 4 \(epochs 2\), not step 6"):
        read_checkpoint(ckpts / "last.pt")
    (ckpts / "best.pt").unlink()
    with pytest.raises(CheckpointError, match=r"last\.pt: its weights are in best\.pt, which is missing"):
        read_checkpoint(ckpts / "last.pt")
    with pytest.raises(ValueError, match="either model_state or weights_of"):
        save_checkpoint(ckpts / "last.pt", meta, net.state_dict(), weights_of="best")
    with pytest.raises(ValueError, match="weights_of must name the other checkpoint"):
        save_checkpoint(ckpts / "best.pt", meta, None, weights_of="best")


def test_format_2_checkpoints_are_still_read(tmp_path):
    net = nn.Linear(3, 2)
    meta = {k: v for k, v in META.to_dict().items() if k != "precision"}
    torch.save({"format": "softennet-checkpoint/2", "meta": meta, "model": net.state_dict(), "weighting": None,
                "training": None}, tmp_path / "best.pt")
    ckpt = read_checkpoint(tmp_path / "best.pt")
    assert ckpt.meta.precision is None and ckpt.meta.global_step == 42 and ckpt.weights_path is None


class _WritesMarker:
    """A pickled object that, unpickled in full, opens (creates) ``path``: code run by loading."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def _with_payload(path, marker):
    """Rewrite the checkpoint ``path`` with one extra entry that would create ``marker`` when loaded."""
    state = torch.load(path, weights_only=True)
    state["extra"] = _WritesMarker(marker)
    torch.save(state, path)


def test_the_payload_runs_code_when_unpickled_in_full(tmp_path):
    import pickle

    pickle.loads(pickle.dumps(_WritesMarker(tmp_path / "ran")))  # what a full unpickle would do
    assert (tmp_path / "ran").exists()


def test_a_checkpoint_carrying_a_pickled_object_is_refused_unrun(tmp_path):
    path = tmp_path / "best.pt"
    save_checkpoint(path, META, nn.Linear(2, 2).state_dict())
    marker = tmp_path / "ran"
    _with_payload(path, marker)
    with pytest.raises(CheckpointError, match=rf"{path}: refused: the file holds a pickled object \(\S*open\) "
                                              "that loading could run as code"):
        read_checkpoint(path)
    assert not marker.exists()


def test_softennet_eval_refuses_a_run_whose_checkpoint_would_run_code(toy_run, tmp_path, capsys):
    from softennet import cli

    run = tmp_path / "run"
    shutil.copytree(toy_run[0], run)
    marker = tmp_path / "ran"
    _with_payload(run / "checkpoints" / "best.pt", marker)
    assert cli.main(["eval", str(run), "--quiet"]) == 2
    out, err = capsys.readouterr()
    assert f"error: {run / 'checkpoints' / 'best.pt'}: refused" in err and out == ""
    assert not marker.exists()
