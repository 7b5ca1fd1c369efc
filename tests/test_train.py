"""The training loop: learns, resumes exactly, stops on non-finite losses, writes its run files."""
import json
import math
import shutil
import warnings

import numpy as np
import pytest
import torch

from softennet import cli
from softennet.checkpoint import read_checkpoint
from softennet.config import config_hash, dump_yaml, load_config
from softennet.training.tblog import GRID_FRAMES
from softennet.training.train import NonFiniteLossError, Trainer, train

# the toy configuration (tests/conftest.py) at 2 epochs of 3 steps, a checkpoint every 2 steps
TRAIN = {
    "data.phantom.seed": 3,
    "data.phantom.frames": 10,
    "data.max_eval_frames": 6,
    "train.epochs": 2,
    "train.max_steps_per_epoch": 3,
    "train.checkpoint_every_steps": 2,
}


@pytest.fixture
def train_config(tiny_config):
    """``train_config(**extra)``: the toy configuration with :data:`TRAIN` and ``extra``."""
    return lambda **extra: tiny_config(**{**TRAIN, **extra})


def tensorboard_events(run_dir):
    """The run's TensorBoard events as TensorBoard reads them (purged steps dropped)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir / "tb"), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    return acc


def scalar_steps(acc, tag):
    return [e.step for e in acc.Scalars(tag)]


class _StopAt:
    """A progress callback that interrupts training after global step ``step``."""

    def __init__(self, step):
        self.step = step

    def __call__(self, event):
        if event.stage == "train" and event.done == self.step:
            raise KeyboardInterrupt


class _DrawAt:
    """A progress callback that, after global step ``step``, draws from Python's, numpy's and
    torch's global generators (what training would draw next) and keeps the draws."""

    def __init__(self, step):
        self.step, self.draws = step, None

    def __call__(self, event):
        if event.stage == "train" and event.done == self.step:
            import random

            self.draws = (random.random(), np.random.standard_normal(3).tolist(), torch.rand(3).tolist())


def test_run_files_and_metrics(tmp_path, tiny_run):
    cfg, trained, metrics = tiny_run(**TRAIN)
    run = tmp_path / "run"
    shutil.copytree(trained, run)  # trained again and re-evaluated below: a copy of the shared run
    for name in ("config.yaml", "metrics.jsonl", "metrics.json", "log.txt", "env.json",
                 "checkpoints/last.pt", "checkpoints/best.pt"):
        assert (run / name).exists(), name
    on_disk = json.loads((run / "metrics.json").read_text())
    for key in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "lumen_iou", "mean_iou"):
        assert math.isfinite(on_disk[key]), key
        assert on_disk[key] == pytest.approx(metrics[key])
    lines = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    train_lines = [l for l in lines if l["kind"] == "train"]
    val_lines = [l for l in lines if l["kind"] == "val"]
    assert [l["step"] for l in train_lines] == list(range(1, 7))
    assert len(val_lines) == 2
    assert {"photometric", "depth", "lumen", "total", "g1", "g2", "alpha", "lr"} <= set(train_lines[0])
    # the compressed alpha schedule of the cpu preset: 1e-4 in epoch 0, 2.5e-4 in epoch 1
    assert train_lines[0]["alpha"] == pytest.approx(1e-4) and train_lines[-1]["alpha"] == pytest.approx(2.5e-4)
    # the cpu preset keeps the last evaluation's checkpoint as best.pt
    assert metrics["best_metric"] == "last" and metrics["best_epoch"] == 1
    # a finished run keeps weights only: no optimiser state in either checkpoint
    last = read_checkpoint(run / "checkpoints/last.pt")
    best = read_checkpoint(run / "checkpoints/best.pt")
    assert last.meta.complete is True and last.meta.global_step == 6 and last.meta.epochs_completed == 2
    assert last.training is None and best.training is None and best.meta.complete is False
    assert best.meta.epochs_completed == best.meta.best_epoch + 1 == 2 and best.meta.camera_model == "pinhole"
    assert last.weighting is not None and set(best.model) == set(last.model)
    assert metrics["epochs_completed"] == 2 and metrics["global_step"] == 6
    _check_frame_table(run, on_disk, cfg)
    # training a finished run again trains nothing and reports the same test metrics
    again = train(cfg, run, progress=False)
    assert again["global_step"] == 6
    for key in ("abs_rel", "lumen_iou"):
        assert again[key] == pytest.approx(metrics[key], abs=1e-6), key
    assert len((run / "metrics.jsonl").read_text().splitlines()) == len(lines)
    assert "run already complete" in (run / "log.txt").read_text()
    # TensorBoard: every training record's terms, the task weights, alpha, lr, pairs/s; each evaluation
    tb = tensorboard_events(run)
    tags = set(tb.Tags()["scalars"])
    assert {"loss/total", "loss/photometric", "loss/depth", "loss/lumen", "weights/g1", "weights/g2",
            "train/alpha", "train/lr", "train/pairs_per_s", "val/abs_rel", "val/lumen_iou", "val/mean_iou"} <= tags
    assert scalar_steps(tb, "loss/total") == [l["step"] for l in train_lines] == list(range(1, 7))
    assert [e.value for e in tb.Scalars("weights/g1")] == pytest.approx([l["g1"] for l in train_lines])
    assert [e.value for e in tb.Scalars("train/alpha")] == pytest.approx([l["alpha"] for l in train_lines])
    assert scalar_steps(tb, "val/abs_rel") == [l["step"] for l in val_lines] == [3, 6]
    assert [e.value for e in tb.Scalars("val/abs_rel")] == pytest.approx([l["abs_rel"] for l in val_lines])
    frames = tb.Images("val/frames")
    # one row per fixed frame (input | depth | lumen), 32 px tiles and 2 px padding
    assert [e.step for e in frames] == [3, 6]
    assert frames[0].height == 2 + GRID_FRAMES * 34 and frames[0].width == 2 + 3 * 34


def _check_frame_table(run, on_disk, cfg):
    """metrics_frames.csv: one row per test frame, named by sequence and frame index, whose means
    (and pooled counts) are metrics.json's values; a finished run that lost it gets it back."""
    from softennet.data.pairs import build_datasets
    from softennet.report.frame_metrics import default_metric_stats, read_frame_table
    from softennet.evaluation.run_eval import ensure_frame_metrics

    table = read_frame_table(run / "metrics_frames.csv")
    test = build_datasets(cfg.data, seed=cfg.seed)["test"]
    assert table.n_frames == on_disk["n_frames"] == len(test) == 6
    assert table.frames == tuple(test.target_frame(i) for i in range(len(test)))
    stats = default_metric_stats()
    for key in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "photometric", "lumen_iou", "mean_iou"):
        assert stats[key].table_value(table) == pytest.approx(on_disk[key], rel=1e-12, abs=1e-15), key
    assert np.median(table.column("scale")) == pytest.approx(on_disk["scale_median"], rel=1e-12)
    # re-evaluation without training gives the same table, byte for byte, and agrees with metrics.json
    first = (run / "metrics_frames.csv").read_bytes()
    (run / "metrics_frames.csv").unlink()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert ensure_frame_metrics(run, device="cpu") == run / "metrics_frames.csv"
    assert (run / "metrics_frames.csv").read_bytes() == first


def test_interrupted_and_resumed_run_matches_uninterrupted(tmp_path, train_config):
    """A run stopped after step 5 and resumed from last.pt (step 4) ends as the uninterrupted run:
    same metrics, per-frame table and log lines. The RNG states of last.pt (plain values and byte
    tensors, read weights-only) restore every generator: after resuming, step 5 leaves them as the
    uninterrupted run's step 5 does (both runs draw there, alike, so the comparison still holds)."""
    cfg = train_config()
    # TensorBoard off in one of them: logging is no part of the result
    straight_draws = _DrawAt(5)
    straight = train(train_config(**{"logging.tensorboard": False}), tmp_path / "straight", progress=straight_draws)
    assert not (tmp_path / "straight/tb").exists()
    with pytest.raises(KeyboardInterrupt):
        train(cfg, tmp_path / "resumed", progress=_StopAt(5))  # last checkpoint at step 4 (mid epoch 1)
    state = read_checkpoint(tmp_path / "resumed/checkpoints/last.pt")
    assert state.meta.global_step == 4 and state.meta.epochs_completed == 1 and not state.meta.complete
    assert state.training["step_in_epoch"] == 1
    rng = state.training["rng"]
    assert rng["torch"].dtype == torch.uint8 and isinstance(rng["python"][1], tuple)
    assert len(rng["numpy"]["key"]) == 624 and all(isinstance(k, int) for k in rng["numpy"]["key"])
    resumed_draws = _DrawAt(5)
    resumed = train(cfg, tmp_path / "resumed", progress=resumed_draws)
    assert straight_draws.draws is not None and resumed_draws.draws == straight_draws.draws
    for key in ("abs_rel", "rmse", "a1", "lumen_iou", "mean_iou"):
        assert resumed[key] == pytest.approx(straight[key], abs=1e-6), key
    lines_a = (tmp_path / "straight/metrics.jsonl").read_text().splitlines()
    lines_b = (tmp_path / "resumed/metrics.jsonl").read_text().splitlines()
    assert len(lines_a) == len(lines_b)
    straight_frames = (tmp_path / "straight/metrics_frames.csv").read_bytes()
    assert straight_frames == (tmp_path / "resumed/metrics_frames.csv").read_bytes()
    assert "resumed from" in (tmp_path / "resumed/log.txt").read_text()
    # the stopped attempt logged step 5 after its checkpoint at step 4: TensorBoard shows each step once
    assert len(list((tmp_path / "resumed/tb").glob("events.out.tfevents.*"))) == 2
    tb = tensorboard_events(tmp_path / "resumed")
    for tag in ("loss/total", "weights/g2", "train/lr"):
        assert scalar_steps(tb, tag) == list(range(1, 7)), tag
    assert scalar_steps(tb, "val/abs_rel") == [3, 6] and [e.step for e in tb.Images("val/frames")] == [3, 6]


def test_train_without_run_dir_trains_into_the_store_once(tmp_path, capsys, train_config):
    cfg = train_config(**{"train.epochs": 1, "train.max_steps_per_epoch": 2})
    config_file = tmp_path / "tiny.yaml"
    config_file.write_text(dump_yaml(cfg))
    store = tmp_path / "store"
    run = store / config_hash(cfg)
    assert cli.main(["train", str(config_file), "--store", str(store), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert f"id {config_hash(cfg)}; run dir {run}" in out and "test: abs_rel=" in out
    status = json.loads((run / "status.json").read_text())  # trained by the sweep worker, under a lease
    assert status["state"] == "done" and status["attempts"] == 1 and not (run / "lease.json").exists()
    assert (run / "metrics.json").is_file() and list((run / "tb").glob("events.out.tfevents.*"))
    first = (run / "metrics.json").read_text()
    assert cli.main(["train", str(config_file), "--store", str(store), "--quiet"]) == 0
    out = capsys.readouterr().out
    abs_rel = json.loads(first)["abs_rel"]
    assert f"run {config_hash(cfg)} is already done: {run}" in out and f"abs_rel={abs_rel:.4f}" in out
    assert (run / "metrics.json").read_text() == first  # not trained, not even re-evaluated
    assert json.loads((run / "status.json").read_text())["attempts"] == 1
    assert cli.main(["train", str(config_file), "--store", str(store), "--quiet", "--json"]) == 0
    captured = capsys.readouterr()  # --json: stdout is the metrics' JSON alone, the other lines on stderr
    assert json.loads(captured.out) == json.loads(first) and "is already done" in captured.err
    assert cli.main(["train", str(config_file), "--store", str(store), "--run-dir", str(tmp_path / "x")]) == 2
    assert "--store and --run-dir: give one" in capsys.readouterr().err


def test_run_dir_with_other_config_is_refused(tmp_path, train_config):
    train(train_config(**{"train.epochs": 1, "train.max_steps_per_epoch": 1}), tmp_path / "r", progress=False)
    with pytest.raises(Exception, match="another configuration"):
        train(train_config(**{"model.pathway": "conv", "train.epochs": 1}), tmp_path / "r", progress=False)


def test_non_finite_loss_names_step_and_term(tmp_path, train_config):
    trainer = Trainer(train_config(), tmp_path / "run", progress=False)
    batch = next(iter(torch.utils.data.DataLoader(trainer.datasets["train"], batch_size=2)))
    batch["target"][0, :, 4:8, 4:8] = float("nan")
    with pytest.raises(NonFiniteLossError, match=r"step 0: loss term '\w+' is not finite"):
        trainer.train_step(batch)


@pytest.mark.parametrize("variant", [
    {"model.tasks": ["depth"], "model.pathway": "none"},
    {"model.tasks": ["lumen"], "model.pathway": "none"},
    {"model.pathway": "conv", "loss.weighting": "fixed", "loss.w_depth": 0.6, "loss.w_lumen": 0.4},
])
def test_paper_variants_train(tmp_path, variant, train_config):
    metrics = train(train_config(**{"train.epochs": 1, "train.max_steps_per_epoch": 2, **variant}),
                    tmp_path / "run", progress=False)
    has_depth = "depth" in variant.get("model.tasks", ["depth", "lumen"])
    has_lumen = "lumen" in variant.get("model.tasks", ["depth", "lumen"])
    assert ("abs_rel" in metrics) == has_depth
    assert ("lumen_iou" in metrics) == has_lumen


def test_double_sphere_trains(tmp_path, train_config):
    cfg = train_config(**{"data.phantom.camera": "double_sphere", "train.epochs": 1, "train.max_steps_per_epoch": 2})
    metrics = train(cfg, tmp_path / "run", progress=False)
    assert metrics["camera_model"] == "double_sphere"
    assert math.isfinite(metrics["abs_rel"])


def test_best_metric_selects_the_minimum_and_unknown_names_are_refused(tmp_path, train_config):
    cfg = train_config(**{"eval.best_metric": "abs_rel", "train.epochs": 3})
    metrics = train(cfg, tmp_path / "run", progress=False)
    vals = [json.loads(l) for l in (tmp_path / "run/metrics.jsonl").read_text().splitlines()]
    vals = [v for v in vals if v["kind"] == "val"]
    best = min(vals, key=lambda v: v["abs_rel"])
    assert metrics["best_epoch"] == best["epoch"] and metrics["best_value"] == pytest.approx(best["abs_rel"])
    with pytest.raises(Exception, match="eval.best_metric: .*unknown metric 'absrel': expected one of abs_rel.*, last"):
        train_config(**{"eval.best_metric": "absrel"})


def test_finished_last_pt_holds_the_final_weights_whichever_checkpoint_is_best(tmp_path, train_config):
    # the same seed trains the same weights; only the selection differs (min vs max abs_rel)
    states = {}
    for mode in ("min", "max"):
        cfg = train_config(**{"eval.best_metric": "abs_rel", "eval.best_mode": mode})
        metrics = train(cfg, tmp_path / mode, progress=False)
        states[mode] = {name: read_checkpoint(tmp_path / mode / "checkpoints" / f"{name}.pt")
                        for name in ("best", "last")}
        assert states[mode]["last"].meta.complete is True
        assert states[mode]["best"].meta.epochs_completed == metrics["best_epoch"] + 1
        assert states[mode]["best"].meta.best_epoch == metrics["best_epoch"]
    assert {states["min"]["best"].meta.epochs_completed, states["max"]["best"].meta.epochs_completed} == {1, 2}
    for mode, ckpts in states.items():  # the final weights are stored once: in best.pt when they are best's
        final_is_best = ckpts["best"].meta.epochs_completed == 2
        assert (ckpts["last"].weights_path == tmp_path / mode / "checkpoints" / "best.pt") == final_is_best, mode
    for key, value in states["min"]["last"].model.items():
        torch.testing.assert_close(states["max"]["last"].model[key], value, rtol=0, atol=0)
    differ = [k for k, v in states["min"]["best"].model.items()
              if v.is_floating_point() and not torch.equal(v, states["max"]["best"].model[k])]
    assert differ, "the two best checkpoints come from different epochs and must differ"


def test_paper_preset_scores_every_row_with_its_last_epoch():
    """As Monodepth2 evaluates: no validation selection, whichever tasks a row has."""
    for tasks, pathway in ((["depth", "lumen"], "pac"), (["depth"], "none"), (["lumen"], "none")):
        for preset in ("paper", "paper_alpha_to_one"):
            cfg = load_config(preset, {"model.tasks": tasks, "model.pathway": pathway})
            assert cfg.eval.best_metric == "last", (preset, tasks)


def test_checkpoint_policy_writes_each_state_once_and_a_finished_run_stores_its_weights_once(tmp_path, monkeypatch,
                                                                                             train_config):
    import softennet.training.train as train_mod

    writes = []
    real_save = train_mod.save_checkpoint

    def counting_save(path, meta, model_state, weighting_state=None, training=None, **kw):
        form = "ref" if kw.get("weights_of") else ("full" if training is not None else "weights")
        writes.append((path.name, meta.global_step, form))
        return real_save(path, meta, model_state, weighting_state, training, **kw)

    monkeypatch.setattr(train_mod, "save_checkpoint", counting_save)
    train(train_config(), tmp_path / "run", progress=False)  # 2 epochs x 3 steps, every 2 steps
    # step 2 (mid epoch 0), 3 (end of epoch 0), 4 (mid epoch 1); step 6 ends the run: best.pt (the cpu
    # preset keeps the last evaluation, so epoch 0's evaluation wrote none) and last.pt naming it
    assert writes == [("last.pt", 2, "full"), ("last.pt", 3, "full"), ("last.pt", 4, "full"),
                      ("best.pt", 6, "weights"), ("last.pt", 6, "ref")]
    files = sorted(p.name for p in (tmp_path / "run/checkpoints").iterdir())
    assert files == ["best.pt", "last.pt"]
    best, last = ((tmp_path / "run/checkpoints" / n).stat().st_size for n in files)
    n_params = sum(v.numel() for v in read_checkpoint(tmp_path / "run/checkpoints/best.pt").model.values())
    assert last < 4096 and n_params * 4 < best < n_params * 4 * 1.05  # weights once, float32, no optimiser


def test_a_run_killed_during_its_test_evaluation_only_evaluates_again(tmp_path, monkeypatch, tiny_run):
    cfg, _, straight = tiny_run(**TRAIN)  # trained before evaluate_frames is replaced below
    import softennet.training.train as train_mod

    real_evaluate_frames = train_mod.evaluate_frames

    def dies_on_test(model, dataset, *args, **kwargs):
        if dataset.split == "test":
            raise KeyboardInterrupt
        return real_evaluate_frames(model, dataset, *args, **kwargs)

    monkeypatch.setattr(train_mod, "evaluate_frames", dies_on_test)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, tmp_path / "killed", progress=False)
    assert not (tmp_path / "killed/metrics.json").exists()
    assert read_checkpoint(tmp_path / "killed/checkpoints/last.pt").meta.complete
    monkeypatch.setattr(train_mod, "evaluate_frames", real_evaluate_frames)
    again = train(cfg, tmp_path / "killed", progress=False)
    for key in ("abs_rel", "rmse", "lumen_iou"):
        assert again[key] == pytest.approx(straight[key], abs=1e-6), key
    assert "run already complete" in (tmp_path / "killed/log.txt").read_text()
    env = json.loads((tmp_path / "killed/env.json").read_text())
    assert env["precision"]["name"] == again_precision(cfg) and env["precision"]["requested"] == "auto"
    assert "avx2" in env["cpu_features"] and env["torch_threads"] >= 1
    # auto trains eager (no compiled step measured faster here), and env.json says so
    assert env["compile"]["enabled"] is False and env["compile"]["requested"] == "auto"


def again_precision(cfg):
    from softennet.precision import resolve_precision

    return resolve_precision(cfg.train.precision, "cpu").name


def test_a_resumed_auto_run_keeps_the_precision_it_started_in(tmp_path, monkeypatch, train_config):
    import softennet.training.train as train_mod
    from softennet.precision import resolve_precision

    cfg = train_config()  # train.precision auto: bf16 on this CPU, fp32 on one without bf16
    started_in = resolve_precision("auto", "cpu").name
    with pytest.raises(KeyboardInterrupt):
        train(cfg, tmp_path / "run", progress=_StopAt(3))  # last checkpoint at step 2
    assert read_checkpoint(tmp_path / "run/checkpoints/last.pt").meta.precision == started_in
    other = "fp32" if started_in == "bf16" else "bf16"
    # another machine, where auto picks the other precision
    monkeypatch.setattr(train_mod, "resolve_precision",
                        lambda requested, device_type: resolve_precision(other if requested == "auto" else requested,
                                                                         device_type))
    trainer = Trainer(cfg, tmp_path / "run", progress=False)
    assert trainer.precision.name == other
    assert trainer.try_resume() and trainer.precision.name == started_in
    assert f"keeping {started_in}" in (tmp_path / "run/log.txt").read_text()


def test_a_compiled_training_step_equals_the_eager_one(tmp_path, tiny_config):
    """train.compile: on (inductor) gives eager's losses and gradients to float rounding, with no
    graph break in the networks and losses. The one inductor compile of the suite: the toy
    configuration's depth task (networks, pose, view synthesis, photometric and smoothness losses)
    at 32 px, batch 1; train.compile: off is the trainer as before the option existed.

    BatchNorm is held at its running statistics (eval mode): in training mode, over the two images
    of this batch and the 1x1 maps of the deepest level at 32 px, the step's gradients are chaotic
    (measured: a 1e-7 relative change of the target image moved the encoder's by 200%), while with
    running statistics the same change moves them by at most 4e-5, so the comparison can fail."""
    from torch._dynamo.utils import counters

    cfg = {"model.tasks": ["depth"], "model.pathway": "none", "train.batch_size": 1}
    eager = Trainer(tiny_config(**cfg, **{"train.compile": "off"}), tmp_path / "eager", progress=False)
    compiled = Trainer(tiny_config(**cfg, **{"train.compile": "on"}), tmp_path / "compiled", progress=False)
    assert not eager.step_fn.choice.enabled and compiled.step_fn.choice.enabled
    assert eager.step_fn.fn == eager._forward_losses  # off: the eager method itself
    batch = next(iter(torch.utils.data.DataLoader(eager.datasets["train"], batch_size=1)))
    counters.clear()
    losses = {}
    for name, trainer in (("eager", eager), ("compiled", compiled)):
        trainer.model.eval()
        losses[name] = trainer.step_fn(lambda fn: trainer._forward_backward(batch, fn))
    assert not counters["graph_break"], dict(counters["graph_break"])
    for key in ("photometric", "smoothness", "total"):
        torch.testing.assert_close(losses["compiled"][key], losses["eager"][key], rtol=1e-5, atol=1e-7)
    # gradients to float32 rounding through the whole network: each parameter's gradient within
    # 1e-3 of its norm (element-wise ratios blow up where a gradient entry is near 0; a wrong
    # gradient is off by its own size)
    errors = {name: float((p_compiled.grad - p_eager.grad).norm() / p_eager.grad.norm().clamp(min=1e-12))
              for (name, p_eager), p_compiled in zip(eager.model.named_parameters(), compiled.model.parameters())
              if p_eager.grad is not None}
    assert len(errors) > 10 and max(errors.values()) < 1e-3, sorted(errors.items(), key=lambda kv: -kv[1])[:5]
