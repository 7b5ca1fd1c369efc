"""Networks: shapes per variant, pathways (alpha limit, directions), pretrained loading, pose, ONNX."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F
import torchvision

from softennet.config import ModelConfig
from softennet.geometry.depth import disp_to_depth
from softennet.nets.softennet import InferenceModel, SoftEnNet, count_parameters
from softennet.nets.decoders import DECODER_CHANNELS, DepthDecoder, LumenDecoder
from softennet.nets.encoder import PretrainedWeightsError, ResNetEncoder
from softennet.nets.pathways import SimplePathwayLayer, TFGLayer

VARIANTS = {
    "baseline_depth": dict(tasks=["depth"], pathway="none"),
    "baseline_lumen": dict(tasks=["lumen"], pathway="none"),
    "simple_pathways": dict(pathway="conv"),
    "softennet": dict(pathway="pac"),
}


_CACHE: dict = {}


def make(seed=0, **kw):
    """A fresh copy of the model a configuration builds (built once per configuration and seed)."""
    key = (seed, repr(sorted(kw.items())))
    if key not in _CACHE:
        torch.manual_seed(seed)
        _CACHE[key] = SoftEnNet.from_config(ModelConfig(**kw)).eval()
    return copy.deepcopy(_CACHE[key])


@pytest.fixture(scope="module", autouse=True)
def _few_threads():
    # the test machine's cores are shared: one thread avoids oversubscription
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
    _CACHE.clear()


@pytest.fixture()
def pac_model():
    return make(0, pathway="pac")


@pytest.mark.parametrize("name", list(VARIANTS))
def test_output_shapes(name):
    model = make(0, **VARIANTS[name])
    tasks = VARIANTS[name].get("tasks", ["depth", "lumen"])
    for H, W in [(64, 64), (32, 96)]:
        with torch.no_grad():
            out = model(torch.rand(1, 3, H, W))
        if "depth" in tasks:
            assert [tuple(d.shape) for d in out["disp"]] == [(1, 1, H >> s, W >> s) for s in range(4)]
            assert all(((d > 0) & (d < 1)).all() for d in out["disp"])
        else:
            assert "disp" not in out
        if "lumen" in tasks:
            assert out["lumen_logits"].shape == (1, 2, H, W)
        else:
            assert "lumen_logits" not in out


# The construction before SoftEnNet.from_config (nets/build.py's field-by-field copy into keyword
# arguments, commit 855853d), at torch.manual_seed(123): sha256 (first 16 hex digits) of the state_dict
# (sorted names, shapes, dtypes, bytes), then the means of disp[0], lumen_logits and pose_features of
# the output for torch.manual_seed(7); torch.rand(1, 3, 64, 64).
OLD_CONSTRUCTION = {
    "preset": ({}, "fa4d50b13b61fe72", 0.4902324963986757, -0.03859482763334654, 1.970524718358547),
    "conv": ({"pathway": "conv"}, "7297d2338f291f06", 0.4866866638622014, -0.056814374988789496, 1.970524718358547),
    "depth": ({"tasks": ["depth"], "pathway": "none"}, "f60407f516116da9", 0.4876211198425153, None,
              1.970524718358547),
    "lumen": ({"tasks": ["lumen"], "pathway": "none"}, "3a9c6523a251aace", None, 0.029009896763975737, None),
    "levels": ({"pathway_levels": [1, 3], "pathway_directions": ["depth_to_lumen"], "pose_order": "pair"},
               "c51131450f790aa9", 0.4876211198425153, -0.08534404801503115, 1.970524718358547),
}


def _state_digest(model) -> str:
    import hashlib

    h = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        tensor = tensor.contiguous()
        h.update(f"{name}:{tuple(tensor.shape)}:{tensor.dtype};".encode())
        h.update(tensor.numpy().tobytes())
    return h.hexdigest()[:16]


@pytest.mark.parametrize("name", list(OLD_CONSTRUCTION))
def test_from_config_builds_the_network_the_old_construction_built(name):
    from softennet.config import load_config

    overrides, digest, disp_mean, lumen_mean, features_mean = OLD_CONSTRUCTION[name]
    if name == "preset":  # the presets share one model section (which the digest then covers)
        configs = [load_config(p).model for p in ("cpu", "paper", "paper_alpha_to_one")]
        assert all(c == configs[0] for c in configs)
    else:
        configs = [overrides]  # a dict is validated as the model section
    torch.manual_seed(123)
    model = SoftEnNet.from_config(configs[0]).eval()
    assert _state_digest(model) == digest
    torch.manual_seed(7)
    with torch.no_grad():
        out = model(torch.rand(1, 3, 64, 64), return_features=True)
    got = [None if key not in out else float((out[key][0] if key == "disp" else out[key]).double().mean())
           for key in ("disp", "lumen_logits", "pose_features")]
    for value, expected in zip(got, (disp_mean, lumen_mean, features_mean)):
        assert (value is None) == (expected is None) and (value is None or value == pytest.approx(expected, rel=1e-5))


def test_the_model_checks_live_in_the_config():
    from softennet.config import ConfigError

    with pytest.raises(ConfigError, match=r"<model config>: model\.pathway: .*unknown pathway kind 'pacc': "
                                          "expected one of none, conv, pac"):
        SoftEnNet.from_config({"pathway": "pacc"})
    with pytest.raises(ConfigError, match="model: .*pathways need both tasks"):
        SoftEnNet.from_config({"tasks": ["depth"]})
    with pytest.raises(TypeError, match="SoftEnNet: expected a ModelConfig, got dict"):
        SoftEnNet({"pathway": "pac"})


def test_bad_image_size_raises():
    model = make(0, tasks=["depth"], pathway="none")
    with pytest.raises(ValueError, match="multiples of 32"):
        model(torch.rand(1, 3, 48, 64))


def test_baselines_have_no_pathways_and_only_their_task():
    depth = make(0, **VARIANTS["baseline_depth"])
    lumen = make(0, **VARIANTS["baseline_lumen"])
    for m in (depth, lumen):
        assert m.pathways is None
        assert not any("pathway" in n for n, _ in m.named_parameters())
        assert not any(isinstance(x, (TFGLayer, SimplePathwayLayer)) for x in m.modules())
    assert not any(n.startswith("lumen") for n, _ in depth.named_parameters())
    assert not any(n.startswith(("depth", "pose")) for n, _ in lumen.named_parameters())
    # a full SoftEnNet = both baselines + the pathway layers: 10 PACs of C*C*9 + C parameters
    full = make(0, pathway="pac")
    pac_params = sum(c * c * 9 + c for c in DECODER_CHANNELS) * 2
    assert count_parameters(full) == count_parameters(depth) + count_parameters(lumen) + pac_params
    conv = make(0, pathway="conv")
    assert count_parameters(conv) - count_parameters(full) == sum(c * c * 9 for c in DECODER_CHANNELS) * 2


def test_baseline_equals_standalone_encoder_decoder():
    """The lockstep forward of a baseline equals running its encoder and decoder on their own."""
    model = make(0, **VARIANTS["baseline_depth"])
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        out = model(x)
        feats = model.depth_encoder(x)
        levels = model.depth_decoder(feats)
        ref = [torch.sigmoid(model.depth_decoder.dispconv[s](levels[s])) for s in range(4)]
    for a, b in zip(out["disp"], ref):
        torch.testing.assert_close(a, b)
    assert [tuple(levels[i].shape[1:]) for i in range(5)] == [
        (DECODER_CHANNELS[i], 64 >> i, 64 >> i) for i in range(5)]


def test_encoder_normalises_input_and_matches_torchvision():
    torch.manual_seed(0)
    enc = ResNetEncoder().eval()
    x = torch.rand(1, 3, 64, 64)
    net = torchvision.models.resnet18(weights=None).eval()
    net.load_state_dict({**enc.state_dict(), "fc.weight": net.fc.weight, "fc.bias": net.fc.bias})
    with torch.no_grad():
        feats = enc(x)
        y = (x - 0.45) / 0.225
        f0 = net.relu(net.bn1(net.conv1(y)))
        f4 = net.layer4(net.layer3(net.layer2(net.layer1(net.maxpool(f0)))))
    assert [tuple(f.shape[1:]) for f in feats] == [(64, 32, 32), (64, 16, 16), (128, 8, 8), (256, 4, 4), (512, 2, 2)]
    torch.testing.assert_close(feats[0], f0)
    torch.testing.assert_close(feats[4], f4)


def _capture_pathway_io(model, x):
    """Run the model, recording each pathway layer's (input, guidance, output)."""
    records = {}
    hooks = [layer.register_forward_hook(
        lambda mod, args, out, key=key: records.__setitem__(key, (args[0], args[1], out)))
        for key, layer in model.pathways.layers.items()]
    try:
        with torch.no_grad():
            model(x)
    finally:
        for h in hooks:
            h.remove()
    return records


def test_alpha_zero_pac_pathway_is_conv_with_same_weights(pac_model):
    model = pac_model
    model.set_alpha(1e-8)
    rec = _capture_pathway_io(model, torch.rand(1, 3, 64, 64))
    assert set(rec) == {f"{lvl}_{d}" for lvl in range(5) for d in ("lumen_to_depth", "depth_to_lumen")}
    for key, (x, g, out) in rec.items():
        pac = model.pathways.layers[key].pac
        conv = F.relu(F.conv2d(x, pac.weight, pac.bias, padding=1))
        torch.testing.assert_close(out, conv, atol=1e-5, rtol=0)
        assert x.shape[1] == DECODER_CHANNELS[int(key[0])] and g.shape == x.shape
    # at alpha = 1 the same layers are not convolutions
    model.set_alpha(1.0)
    rec = _capture_pathway_io(model, torch.rand(1, 3, 64, 64))
    x, g, out = rec["2_lumen_to_depth"]
    pac = model.pathways.layers["2_lumen_to_depth"].pac
    assert (out - F.relu(F.conv2d(x, pac.weight, pac.bias, padding=1))).abs().max() > 1e-4


def test_alpha_zero_whole_model_equals_conv_replacement(pac_model):
    """Second implementation: swap every TFG layer for ReLU(conv) with its weights; alpha ~ 0 agrees."""
    model = pac_model
    model.set_alpha(1e-7)

    class ConvOnly(torch.nn.Module):
        def __init__(self, pac):
            super().__init__()
            self.pac = pac

        def forward(self, x, guidance, alpha):
            return F.relu(F.conv2d(x, self.pac.weight, self.pac.bias, padding=1))

    ref_model = copy.deepcopy(model)
    for key in list(ref_model.pathways.layers):
        ref_model.pathways.layers[key] = ConvOnly(ref_model.pathways.layers[key].pac)
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        a, b = model(x), ref_model(x)
    for s in range(4):
        torch.testing.assert_close(a["disp"][s], b["disp"][s], atol=1e-5, rtol=0)
    torch.testing.assert_close(a["lumen_logits"], b["lumen_logits"], atol=1e-4, rtol=0)


@pytest.mark.parametrize("pathway", ["none", "conv", "pac"])
def test_set_alpha_changes_outputs_only_with_pathways(pathway):
    model = make(0, pathway=pathway)
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        model.set_alpha(1.0)
        a = model(x)
        model.set_alpha(0.3)
        b = model(x)
    diff = max((a["disp"][0] - b["disp"][0]).abs().max().item(),
               (a["lumen_logits"] - b["lumen_logits"]).abs().max().item())
    if pathway == "none":
        assert diff == 0.0 and model.alpha is None
    else:
        assert diff > 1e-6
        assert model.alpha == pytest.approx(0.3)
        assert float(model.state_dict()["pathways.alpha"]) == pytest.approx(0.3)


def test_set_alpha_rejects_negative(pac_model):
    with pytest.raises(ValueError, match="PAC-alpha"):
        pac_model.set_alpha(-1.0)


def test_pathway_directions_and_levels():
    """With only lumen->depth, the lumen network never sees depth features, and vice versa."""
    x = torch.rand(1, 3, 64, 64)
    one_way = make(0, pathway="pac", pathway_directions=["lumen_to_depth"], pathway_levels=[1, 3])
    assert set(one_way.pathways.layers) == {"1_lumen_to_depth", "3_lumen_to_depth"}
    assert one_way.pathways.layers["1_lumen_to_depth"].pac.weight.shape == (32, 32, 3, 3)
    both = make(0, pathway="pac", pathway_levels=[1, 3])
    for model, lumen_should_change in [(one_way, False), (both, True)]:
        model.set_alpha(1.0)
        with torch.no_grad():
            a = model(x)
            for p in model.depth_decoder.parameters():
                p.add_(0.05 * torch.randn_like(p))
            b = model(x)
        changed = (a["lumen_logits"] - b["lumen_logits"]).abs().max().item() > 1e-6
        assert changed == lumen_should_change
        assert (a["disp"][0] - b["disp"][0]).abs().max() > 1e-6


def test_disp_to_depth_closed_form():
    d = torch.linspace(0, 1, 11)
    depth = disp_to_depth(d, 0.1, 20.0)
    assert depth[0].item() == pytest.approx(20.0) and depth[-1].item() == pytest.approx(0.1)
    ref = [1.0 / (1 / 20.0 + (1 / 0.1 - 1 / 20.0) * v) for v in d.tolist()]
    np.testing.assert_allclose(depth.numpy(), ref, rtol=1e-6)
    assert (depth[1:] < depth[:-1]).all()


def test_pose_shapes_rigidity_and_feature_reuse(pac_model):
    model = pac_model.train()
    t, s = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    T = model.pose(t, s)
    assert T.shape == (2, 4, 4)
    R = T[:, :3, :3]
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3).expand(2, 3, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(T[:, 3], torch.tensor([0.0, 0, 0, 1]).expand(2, 4))
    # the 0.01 scaling keeps the initial motion small
    assert T[:, :3, 3].abs().max() < 0.1
    # the pose decoder shares (and trains) the depth encoder
    T[:, :3, 3].sum().backward()
    assert model.depth_encoder.layer4[0].conv1.weight.grad.abs().sum() > 0
    model.eval()
    with torch.no_grad():
        ft = model(t, return_features=True)["pose_features"]
        fs = model(s, return_features=True)["pose_features"]
        torch.testing.assert_close(model.pose(t, s, ft, fs), model.pose(t, s))
    lumen_only = make(0, **VARIANTS["baseline_lumen"])
    with pytest.raises(RuntimeError, match="no depth task"):
        lumen_only.pose(t, s)


def test_pose_scale_multiplies_the_pose_output():
    torch.manual_seed(0)
    small = SoftEnNet.from_config(ModelConfig(pathway="none", pose_scale=0.01)).eval()
    large = SoftEnNet.from_config(ModelConfig(pathway="none", pose_scale=0.1)).eval()
    large.load_state_dict(small.state_dict())
    t, s = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        f_t, f_s = small.depth_encoder(t)[-1], small.depth_encoder(s)[-1]
        aa_small, tr_small = small.pose_decoder(f_t, f_s)
        aa_large, tr_large = large.pose_decoder(f_t, f_s)
    torch.testing.assert_close(aa_large, 10 * aa_small)
    torch.testing.assert_close(tr_large, 10 * tr_small)
    with pytest.raises(ValueError, match="pose_scale"):
        ModelConfig(pose_scale=0.0)


def test_pose_reads_pairs_in_time_order_and_inverts_backward_pairs():
    """pose_order "temporal": a pair whose source is the earlier frame is read as (source, target) and
    the result inverted; "pair" ignores source_after. Mixed batches match per-pair calls."""
    from softennet.geometry.pose import invert_pose

    torch.manual_seed(0)
    model = SoftEnNet.from_config(ModelConfig(pathway="none", pose_scale=0.1)).eval()
    t, s = torch.rand(3, 3, 64, 64), torch.rand(3, 3, 64, 64)
    after = torch.tensor([True, False, True])
    with torch.no_grad():
        T = model.pose(t, s, source_after=after)
        forward = model.pose(t, s)                      # decoder(target, source)
        backward = model.pose(s, t)                     # decoder(source, target) = T_{s->t}
        assert T.shape == (3, 4, 4)
        torch.testing.assert_close(T[after], forward[after])
        torch.testing.assert_close(T[~after], invert_pose(backward[~after]))
        # T_{t->s} for a backward pair composes with the decoder's own T_{s->t} to the identity
        torch.testing.assert_close(T[1] @ backward[1], torch.eye(4), atol=1e-5, rtol=0)
        # the decoder is not symmetric, so the order matters: the backward pair differs from "pair" order
        assert (T[1] - forward[1]).abs().max() > 1e-6
        for i in range(3):
            torch.testing.assert_close(model.pose(t[i:i + 1], s[i:i + 1], source_after=after[i:i + 1]),
                                       T[i:i + 1])
        model.pose_order = "pair"
        torch.testing.assert_close(model.pose(t, s, source_after=after), forward)
        model.pose_order = "temporal"
        with pytest.raises(ValueError, match="one flag per pair"):
            model.pose(t, s, source_after=torch.tensor([True, False]))
    with pytest.raises(ValueError, match="pose_order"):
        ModelConfig(pose_order="reverse")


def _save_resnet18(path, seed=3):
    torch.manual_seed(seed)
    state = torchvision.models.resnet18(weights=None).state_dict()
    torch.save(state, path)
    return state


def test_pretrained_loading(tmp_path):
    path = tmp_path / "resnet18.pth"
    state = _save_resnet18(path)
    model = make(0, pathway="pac", pretrained=str(path))
    for enc in (model.depth_encoder, model.lumen_encoder):
        torch.testing.assert_close(enc.conv1.weight, state["conv1.weight"])
        torch.testing.assert_close(enc.layer4[1].bn2.running_var, state["layer4.1.bn2.running_var"])
    random_model = make(0, pathway="pac")
    assert not torch.equal(random_model.depth_encoder.conv1.weight, state["conv1.weight"])


def test_pretrained_bad_files(tmp_path):
    missing = tmp_path / "nope.pth"
    with pytest.raises(PretrainedWeightsError, match=r"nope\.pth: pretrained weights file does not exist"):
        ResNetEncoder(missing)
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(PretrainedWeightsError, match=r"garbage\.pth: cannot be read"):
        ResNetEncoder(garbage)
    state = torchvision.models.resnet18(weights=None).state_dict()
    renamed = {("backbone." + k): v for k, v in state.items()}
    torch.save(renamed, tmp_path / "renamed.pth")
    with pytest.raises(PretrainedWeightsError, match=r"renamed\.pth: not a torchvision resnet18.*missing keys"):
        ResNetEncoder(tmp_path / "renamed.pth")
    state["conv1.weight"] = torch.zeros(64, 1, 7, 7)
    torch.save(state, tmp_path / "shape.pth")
    with pytest.raises(PretrainedWeightsError, match=r"shape\.pth: shape mismatch: conv1.weight"):
        ResNetEncoder(tmp_path / "shape.pth")
    # a UserError: the CLI reports it without a traceback
    from softennet.errors import UserError
    assert issubclass(PretrainedWeightsError, UserError)


def test_decoder_heads_by_level():
    dec, lum = DepthDecoder(), LumenDecoder()
    x = torch.rand(1, 16, 8, 8)
    assert dec.head(4, torch.rand(1, 256, 2, 2)) is None and lum.head(1, torch.rand(1, 32, 4, 4)) is None
    assert dec.head(0, x).shape == (1, 1, 8, 8) and lum.head(0, x).shape == (1, 2, 8, 8)


def test_inference_model_onnx_dynamic_batch(pac_model, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    model = pac_model
    model.set_alpha(0.5)
    wrapper = InferenceModel(model).eval()
    assert wrapper.output_names == ("depth", "lumen")
    path = tmp_path / "softennet.onnx"
    torch.onnx.export(wrapper, (torch.rand(1, 3, 64, 64),), str(path), dynamo=False, opset_version=17,
                      input_names=["image"], output_names=list(wrapper.output_names),
                      dynamic_axes={"image": {0: "batch"}, "depth": {0: "batch"}, "lumen": {0: "batch"}})
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for batch in (1, 3):
        x = torch.rand(batch, 3, 64, 64)
        depth, lumen = sess.run(None, {"image": x.numpy()})
        with torch.no_grad():
            ref_depth, ref_lumen = wrapper(x)
        assert depth.shape == (batch, 1, 64, 64) and lumen.shape == (batch, 2, 64, 64)
        rel = np.abs(depth - ref_depth.numpy()) / ref_depth.numpy()
        assert rel.max() < 1e-4
        np.testing.assert_allclose(lumen.sum(axis=1), 1.0, atol=1e-5)
        np.testing.assert_allclose(lumen, ref_lumen.numpy(), atol=1e-5)
        assert ((0.1 <= depth) & (depth <= 20.0)).all()


def test_pretrained_torchvision_uses_hub_cache(tmp_path, monkeypatch):
    """``pretrained: torchvision`` loads torchvision's ImageNet file from the torch hub cache (filled
    here with a random state_dict under the official name, so no network is needed)."""
    from softennet.nets.encoder import TORCHVISION_WEIGHTS

    url = torchvision.models.ResNet18_Weights.IMAGENET1K_V1.url
    cache = tmp_path / "hub" / "checkpoints"
    cache.mkdir(parents=True)
    state = _save_resnet18(cache / url.rsplit("/", 1)[-1], seed=9)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    enc = ResNetEncoder(TORCHVISION_WEIGHTS)
    torch.testing.assert_close(enc.layer2[0].conv1.weight, state["layer2.0.conv1.weight"])
