"""train.compile: the auto rule, config validation, the run id, the cache folder and the fallback
when a compile fails (through dynamo with a backend that fails: tracing only, no inductor compile)."""
import pytest
import torch

from softennet.training.compile import (CACHE_ENV, CompileChoice, CompiledStep, CompileError, compile_cache_dir,
                                        resolve_compile, use_compile_cache)


@pytest.mark.parametrize("requested, device, precision, enabled", [
    ("on", "cpu", "bf16", True), ("off", "cpu", "fp32", False), ("auto", "cpu", "fp32", False),
    ("auto", "cpu", "bf16", False), ("auto", "cuda", "fp16", False)])
def test_resolve_compile_rule(requested, device, precision, enabled):
    """auto compiles only where a compiled step was measured faster: nowhere yet (on the AMD EPYC
    the compiled fp32 step ran at 0.96x eager)."""
    choice = resolve_compile(requested, device, precision)
    assert choice.enabled is enabled and choice.requested == requested and choice.reason


def test_auto_compiles_where_measured_faster(monkeypatch):
    import softennet.training.compile

    monkeypatch.setattr(softennet.training.compile, "COMPILED_FASTER", frozenset({("cuda", "bf16")}))
    assert resolve_compile("auto", "cuda", "bf16").enabled and not resolve_compile("auto", "cuda", "fp32").enabled


def test_resolve_compile_rejects_unknown_values():
    from softennet.errors import UserError

    with pytest.raises(UserError, match="train.compile: expected one of auto, on, off, got 'yes'"):
        resolve_compile("yes", "cpu", "fp32")


def test_config_key_is_validated_and_auto_is_not_part_of_the_run_id(tiny_config):
    from softennet.config import ConfigError, config_hash

    assert tiny_config().train.compile == "auto"
    # YAML 1.1 reads a bare on / off as a boolean
    assert tiny_config(**{"train.compile": True}).train.compile == "on"
    assert tiny_config(**{"train.compile": False}).train.compile == "off"
    with pytest.raises(ConfigError, match="train.compile: Input should be 'auto', 'on' or 'off'"):
        tiny_config(**{"train.compile": "fast"})
    # auto (the machine decides) keeps every id; an explicit on / off pins it, so a sweep can compare them
    ids = {mode: config_hash(tiny_config(**{"train.compile": mode})) for mode in ("auto", "on", "off")}
    assert ids["auto"] == config_hash(tiny_config()) and len(set(ids.values())) == 3


def test_compile_cache_sits_beside_the_phantom_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("SOFTENNET_CACHE", str(tmp_path / "phantom"))
    monkeypatch.delenv(CACHE_ENV, raising=False)
    assert compile_cache_dir() == tmp_path / "inductor"
    assert use_compile_cache() == str(tmp_path / "inductor") and (tmp_path / "inductor").is_dir()
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "mine"))  # set by the user: kept
    assert use_compile_cache() == str(tmp_path / "mine")
    # importing torch's dynamo sets the variable to inductor's temporary default: that is not the user's
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir
    import softennet.training.train  # noqa: F401  (the import that set it in a sweep's workers)
    monkeypatch.setenv(CACHE_ENV, default_cache_dir())
    assert use_compile_cache() == str(tmp_path / "inductor")


def _failing_backend(gm, example_inputs):
    raise RuntimeError("no C++ compiler")


def _step(x):
    return (x * 2).sum()


def test_auto_falls_back_to_eager_with_a_warning(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv(CACHE_ENV, str(tmp_path))
    told = []
    step = CompiledStep(_step, CompileChoice(True, "auto", "auto: test"), on_fallback=told.append,
                        backend=_failing_backend)
    x = torch.arange(3.0)
    assert step(lambda fn: fn(x)).item() == 6.0  # computed eager after the failed compile
    assert not step.choice.enabled and "torch.compile failed" in step.choice.reason
    assert told == [step.choice]
    assert "train.compile auto: torch.compile failed" in capsys.readouterr().err
    assert step(lambda fn: fn(x)).item() == 6.0 and len(told) == 1  # eager from then on, told once


def test_on_raises_a_clear_error_when_compile_fails(monkeypatch, tmp_path):
    monkeypatch.setenv(CACHE_ENV, str(tmp_path))
    step = CompiledStep(_step, CompileChoice(True, "on", "asked for"), backend=_failing_backend)
    with pytest.raises(CompileError, match="train.compile: on, but torch.compile failed .*no C\\+\\+ compiler"):
        step(lambda fn: fn(torch.ones(2)))


def test_an_error_of_the_step_itself_is_not_taken_for_a_failed_compile(monkeypatch, tmp_path):
    monkeypatch.setenv(CACHE_ENV, str(tmp_path))
    step = CompiledStep(_step, CompileChoice(False, "off", "asked for"))

    def run(fn):
        raise ValueError("bad batch")

    with pytest.raises(ValueError, match="bad batch"):
        step(run)
