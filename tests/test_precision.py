"""Training precision: the selection rule, the configuration key, and what runs under autocast."""
import pytest
import torch

from softennet.config import ConfigError, config_hash, load_config
from softennet.precision import (PrecisionError, cpu_features, cpu_has_native_bf16, network_autocast,
                                 resolve_precision, to_float32)


@pytest.mark.parametrize("requested, device, cpu_bf16, cuda_bf16, expected", [
    ("auto", "cpu", True, None, "bf16"),
    ("auto", "cpu", False, None, "fp32"),
    ("auto", "cuda", None, True, "bf16"),
    ("auto", "cuda", None, False, "fp16"),   # an older GPU: float16 with a gradient scaler
    ("fp32", "cuda", None, True, "fp32"),
    ("fp32", "cpu", True, None, "fp32"),
    ("bf16", "cpu", False, None, "bf16"),    # allowed, emulated (slow); said in the reason
    ("fp16", "cuda", None, False, "fp16"),
])
def test_selection_rule(requested, device, cpu_bf16, cuda_bf16, expected):
    p = resolve_precision(requested, device, cpu_bf16=cpu_bf16, cuda_bf16=cuda_bf16)
    assert p.name == expected and p.requested == requested
    assert p.uses_scaler == (expected == "fp16")
    assert p.dtype == {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[expected]
    if requested == "bf16" and device == "cpu" and not cpu_bf16:
        assert "emulated" in p.reason


def test_fp16_on_cpu_and_bf16_on_an_old_gpu_are_errors():
    with pytest.raises(PrecisionError, match="train.precision: fp16 needs a CUDA device"):
        resolve_precision("fp16", "cpu", cpu_bf16=True)
    with pytest.raises(PrecisionError, match="bf16 asked for but this CUDA device does not support bfloat16"):
        resolve_precision("bf16", "cuda", cuda_bf16=False)
    with pytest.raises(PrecisionError, match="expected one of fp32, bf16, fp16, auto, got 'fp8'"):
        resolve_precision("fp8", "cpu")


def test_auto_on_this_cpu_follows_its_instruction_sets(monkeypatch):
    features = cpu_features()
    assert set(features) >= {"avx2", "avx512_f", "avx512_bf16", "amx_bf16", "amx_int8"}
    native = any(features[k] for k in ("avx512_bf16", "amx_bf16", "bf16", "sve_bf16"))
    assert cpu_has_native_bf16(features) == native
    assert resolve_precision("auto", "cpu").name == ("bf16" if native else "fp32")

    # the kernel's flags (the fallback without torch's detection) agree with torch on every x86 feature
    def unavailable():
        raise AttributeError("no torch.cpu.get_capabilities")

    monkeypatch.setattr(torch.cpu, "get_capabilities", unavailable)
    from_kernel = cpu_features()
    if open("/proc/cpuinfo").read().count("flags"):
        for name in ("avx2", "avx512_f", "avx512_bf16", "amx_bf16", "amx_int8", "fma3", "f16c"):
            assert from_kernel[name] == features[name], name


def test_config_key_is_part_of_the_run_id_and_amp_is_gone():
    ids = {p: config_hash(load_config("cpu", {"train.precision": p})) for p in ("fp32", "bf16", "fp16", "auto")}
    assert len(set(ids.values())) == 4
    assert load_config("cpu").train.precision == "auto"
    with pytest.raises(ConfigError, match="train.precision: Input should be 'fp32', 'bf16', 'fp16' or 'auto'"):
        load_config("cpu", {"train.precision": "half"})
    with pytest.raises(ConfigError, match="amp: removed; use train.precision"):
        load_config("cpu", {"train.amp": True})


def test_to_float32_casts_nested_outputs_and_leaves_integers():
    out = to_float32({"disp": [torch.ones(2, dtype=torch.bfloat16)], "n": torch.tensor([1]), "x": 3,
                      "pair": (torch.zeros(1, dtype=torch.float16),)})
    assert out["disp"][0].dtype == torch.float32 and out["pair"][0].dtype == torch.float32
    assert out["n"].dtype == torch.int64 and out["x"] == 3 and isinstance(out["pair"], tuple)


@pytest.fixture
def make_trainer(tiny_config, tmp_path):
    """``make_trainer(precision)``: a Trainer of the toy configuration at that ``train.precision``."""
    from softennet.training.train import Trainer

    return lambda precision: Trainer(tiny_config(**{"train.precision": precision}), tmp_path / f"run_{precision}",
                                     progress=False)


def test_networks_run_in_bf16_and_everything_after_them_in_float32(make_trainer, monkeypatch):
    """Under bf16 the networks' convolutions compute in bfloat16, while the losses receive float32
    tensors, the pose is float32 and computed outside autocast, and weights and Adam state stay float32."""
    import softennet.training.train as train_mod

    trainer = make_trainer("bf16")
    assert trainer.precision.name == "bf16" and not trainer.scaler.is_enabled()
    seen = {}
    conv_dtypes = set()

    def spy_losses(batch, outputs_t, outputs_s, T_t2s, *args, **kwargs):
        seen["autocast"] = torch.is_autocast_enabled("cpu")
        seen["dtypes"] = {t.dtype for out in (outputs_t, outputs_s) for v in out.values()
                          for t in (v if isinstance(v, list) else [v])}
        seen["pose"] = T_t2s.dtype
        return real_losses(batch, outputs_t, outputs_s, T_t2s, *args, **kwargs)

    real_losses = train_mod.compute_losses
    monkeypatch.setattr(train_mod, "compute_losses", spy_losses)
    hooks = [m.register_forward_hook(lambda mod, inp, out: conv_dtypes.add(out.dtype))
             for m in trainer.model.modules() if isinstance(m, torch.nn.Conv2d)]
    batch = next(iter(torch.utils.data.DataLoader(trainer.datasets["train"], batch_size=2)))
    losses = trainer.train_step(batch)
    for h in hooks:
        h.remove()
    assert conv_dtypes == {torch.bfloat16}
    assert seen == {"autocast": False, "dtypes": {torch.float32}, "pose": torch.float32}
    assert losses["total"].dtype == torch.float32 and torch.isfinite(losses["total"])
    assert {p.dtype for p in trainer.model.parameters()} == {torch.float32}
    assert {p.dtype for p in trainer.weighting.parameters()} == {torch.float32}
    states = [s for s in trainer.optimizer.state.values()]
    assert states and {s["exp_avg"].dtype for s in states} == {torch.float32}


def test_fp32_runs_no_autocast_and_gives_other_numbers_than_bf16(make_trainer):
    results = {}
    for precision in ("fp32", "bf16"):
        trainer = make_trainer(precision)
        conv_dtypes = set()
        hooks = [m.register_forward_hook(lambda mod, inp, out: conv_dtypes.add(out.dtype))
                 for m in trainer.model.modules() if isinstance(m, torch.nn.Conv2d)]
        batch = next(iter(torch.utils.data.DataLoader(trainer.datasets["train"], batch_size=2)))
        results[precision] = float(trainer.train_step(batch)["total"].detach())
        for h in hooks:
            h.remove()
        assert conv_dtypes == ({torch.float32} if precision == "fp32" else {torch.bfloat16})
    # the same seed and batch: close (bf16 keeps ~3 significant digits), not identical
    assert results["bf16"] == pytest.approx(results["fp32"], rel=0.05) and results["bf16"] != results["fp32"]


def test_network_autocast_is_a_no_op_for_fp32():
    p = resolve_precision("fp32", "cpu")
    conv = torch.nn.Conv2d(3, 4, 3)
    with network_autocast(p, "cpu"):
        assert not torch.is_autocast_enabled("cpu")
        assert conv(torch.rand(1, 3, 8, 8)).dtype == torch.float32
    with network_autocast(resolve_precision("bf16", "cpu"), "cpu"):
        assert conv(torch.rand(1, 3, 8, 8)).dtype == torch.bfloat16


def test_fp16_run_on_cpu_is_refused_before_training(make_trainer):
    from softennet.errors import UserError

    with pytest.raises(UserError, match="fp16 needs a CUDA device"):
        make_trainer("fp16")


def test_the_fp16_branch_scales_gradients_and_steps(make_trainer):
    """The CUDA fp16 path (autocast float16 + GradScaler) exercised on the CPU, where torch has both:
    the scaler is on, its scale is saved with the training state, and the step updates the weights."""
    from softennet.precision import Precision

    trainer = make_trainer("fp32")
    trainer._set_precision(Precision("fp16", "fp16", "test: the CUDA branch on a CPU"))
    assert trainer.scaler.is_enabled()
    before = {k: v.clone() for k, v in trainer.model.state_dict().items() if v.is_floating_point()}
    batch = next(iter(torch.utils.data.DataLoader(trainer.datasets["train"], batch_size=2)))
    losses = trainer.train_step(batch)
    assert torch.isfinite(losses["total"])
    assert trainer._training_state()["scaler"]["scale"] > 0
    after = trainer.model.state_dict()
    changed = [k for k, v in before.items() if not torch.equal(v, after[k])]
    # a first fp16 step may be skipped when the initial scale overflows; then the scale has dropped
    assert changed or trainer.scaler.get_scale() < 2.0**16
