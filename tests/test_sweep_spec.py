"""Sweep spec grammar: expansion (deterministic, cartesian/zip/seeds), labels, ids shared across
sweeps, and every validation error naming the file, the key path and what was expected."""
import json
from pathlib import Path

import pytest
import yaml

from softennet.cli import main
from softennet.config import config_hash, load_config
from softennet.errors import UserError
from softennet.sweep.datacheck import preflight
from softennet.sweep.spec import SweepError, load_sweep, load_sweeps, unique_variants, with_data_root

REPO = Path(__file__).resolve().parents[1]
PAPER = [REPO / "sweeps" / "paper" / f"table{i}.yaml" for i in (1, 2, 3)]
PHANTOM = [REPO / "sweeps" / "phantom" / f"table{i}.yaml" for i in (1, 2, 3)]


def write(path: Path, data) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data, sort_keys=False) if not isinstance(data, str) else data)
    return path


def spec(tmp_path, name="s.yaml", **fields):
    data = {"base": "cpu", **fields}
    return write(tmp_path / name, data)


# ---------------------------------------------------------------------------------------------
# expansion


def test_grid_is_the_cartesian_product_in_file_order(tmp_path):
    path = spec(tmp_path, grid={"alpha.value": [0.1, 1.0], "model.pathway": ["conv", "pac"]},
                variants=[{"label": "v", "overrides": {"alpha.mode": "fixed"}}])
    s = load_sweep(path)
    expected = []
    for a in (0.1, 1.0):  # reference: explicit nested loop, first key outermost
        for p in ("conv", "pac"):
            expected.append((a, p))
    got = [(v.config.alpha.value, v.config.model.pathway) for v in s.variants]
    assert got == expected
    assert [v.label for v in s.variants] == ["v/alpha=0.1,pathway=conv", "v/alpha=0.1,pathway=pac",
                                             "v/alpha=1,pathway=conv", "v/alpha=1,pathway=pac"]
    # each id is the config layer's hash of exactly that configuration
    for v, (a, p) in zip(s.variants, expected):
        ref = load_config("cpu", {"alpha.mode": "fixed", "alpha.value": a, "model.pathway": p})
        assert v.id == config_hash(ref)


def test_zip_pairs_lists_and_templates_fill_labels(tmp_path):
    path = spec(tmp_path, variants=[{
        "label": "w={w_depth},{w_lumen}", "display": "SoftEnNet ({w_depth}, {w_lumen})",
        "overrides": {"loss.weighting": "fixed"},
        "zip": {"loss.w_depth": [0.4, 0.6, 1.0], "loss.w_lumen": [0.6, 0.4, 1.0]}}])
    s = load_sweep(path)
    assert [(v.config.loss.w_depth, v.config.loss.w_lumen) for v in s.variants] == [(0.4, 0.6), (0.6, 0.4), (1.0, 1.0)]
    assert [v.label for v in s.variants] == ["w=0.4,0.6", "w=0.6,0.4", "w=1.0,1.0"]
    assert s.variants[2].display == "SoftEnNet (1.0, 1.0)"
    # overrides list only keys whose value differs from the base (1.0 is the default weight)
    assert s.variants[0].overrides == {"loss.weighting": "fixed", "loss.w_depth": 0.4, "loss.w_lumen": 0.6}
    assert s.variants[2].overrides == {"loss.weighting": "fixed"}


def test_auto_labels_without_variants_and_top_level_axes_times_variants(tmp_path):
    s = load_sweep(spec(tmp_path, grid={"alpha.value": [0.0001, 0.01]}))
    assert [v.label for v in s.variants] == ["alpha=0.0001", "alpha=0.01"]
    s2 = load_sweep(spec(tmp_path, name="t.yaml", grid={"loss.w_depth": [0.5, 2.0]},
                         variants=[{"label": "a"}, {"label": "b", "overrides": {"model.pathway": "conv"}}]))
    assert [v.label for v in s2.variants] == ["a/w_depth=0.5", "a/w_depth=2", "b/w_depth=0.5", "b/w_depth=2"]
    assert s2.variants[3].config.model.pathway == "conv" and s2.variants[3].config.loss.w_depth == 2.0


def test_seeds_give_one_run_per_seed_with_distinct_ids(tmp_path):
    s = load_sweep(spec(tmp_path, seeds=[0, 1, 7], variants=[{"label": "a"}, {"label": "b",
                                                                            "overrides": {"model.pathway": "conv"}}]))
    assert [(v.label, v.seed) for v in s.variants] == [("a", 0), ("a", 1), ("a", 7), ("b", 0), ("b", 1), ("b", 7)]
    assert [v.config.seed for v in s.variants] == [0, 1, 7, 0, 1, 7]
    assert len({v.id for v in s.variants}) == 6
    assert s.variants[1].key == "a@seed=1"
    assert s.variants[1].overrides == {"seed": 1}


def test_expansion_is_deterministic(tmp_path):
    path = spec(tmp_path, seeds=[3, 1], grid={"alpha.value": [1.0, 0.1]},
                variants=[{"label": "x", "zip": {"loss.w_depth": [1, 2], "loss.w_lumen": [3, 4]}}])
    a, b = load_sweep(path), load_sweep(path)
    assert [(v.label, v.seed, v.id) for v in a.variants] == [(v.label, v.seed, v.id) for v in b.variants]
    assert a.spec_hash == b.spec_hash and len(a.spec_hash) == 12
    assert len(a.variants) == 2 * 2 * 2  # top grid x own zip x seeds


def test_base_may_be_inline_with_extends_and_files_may_extend_files(tmp_path):
    write(tmp_path / "root.yaml", {"extends": "cpu", "train": {"epochs": 3}})
    write(tmp_path / "mid.yaml", {"extends": "root.yaml", "train": {"batch_size": 5}})
    s = load_sweep(spec(tmp_path, base={"extends": "mid.yaml", "data": {"height": 32}}, variants=[{"label": "a"}]))
    cfg = s.variants[0].config
    assert (cfg.train.epochs, cfg.train.batch_size, cfg.data.height, cfg.data.width) == (3, 5, 32, 64)


def test_shared_softennet_run_has_one_id_across_the_paper_tables():
    specs = load_sweeps(PAPER)
    soft = {s.name: s.variant("softennet").id for s in specs}
    assert len(set(soft.values())) == 1, soft
    # baselines are shared between Tables I and II as well
    assert specs[0].variant("baseline_depth").id == specs[1].variant("baseline_depth").id
    ids = [v.id for v in unique_variants(specs)]
    assert len(ids) == len(set(ids)) == 4 + 4 + 6  # table1, + 4 fixed weights, + 5 alphas + schedule_to_one
    t3 = specs[2]
    assert [v.paper_row for v in t3.variants[:5]] == ["0.0001", "0.001", "0.01", "0.1", "1.0"]
    assert [v.config.alpha.value for v in t3.variants[:5]] == [1e-4, 1e-3, 1e-2, 0.1, 1.0]
    assert {v.config.alpha.mode for v in t3.variants[:5]} == {"fixed"}
    t2 = {v.paper_row: v for v in specs[1].variants}
    assert t2["SoftEnNet (0.7, 0.3)"].config.loss.weighting == "fixed"
    assert (t2["SoftEnNet (0.7, 0.3)"].config.loss.w_depth, t2["SoftEnNet (0.7, 0.3)"].config.loss.w_lumen) == (0.7, 0.3)
    base = specs[0].variant("softennet").config
    assert (base.train.epochs, base.train.batch_size, base.data.height, base.data.dataset) == (40, 20, 256, "ucl2019")
    assert base.loss.weighting == "learned" and base.alpha.mode == "geometric" and base.model.pathway == "pac"


def test_phantom_twins_share_one_base_and_one_softennet_run():
    specs = load_sweeps(PHANTOM)
    assert [s.seeds for s in specs] == [[0, 1, 2]] * 3
    for seed in (0, 1, 2):
        assert len({s.variant("softennet", seed).id for s in specs}) == 1
    for s in specs:
        for v in s.variants:
            assert v.config.data.dataset == "phantom" and v.config.data.root is None
            assert v.config.train.epochs == specs[0].variants[0].config.train.epochs
    assert len(unique_variants(specs)) == 14 * 3  # Table III adds schedule_to_one; three seeds each


@pytest.mark.parametrize("paths", [PHANTOM, PAPER], ids=["phantom", "paper"])
def test_the_papers_four_claims_are_declared(paths):
    specs = load_sweeps(paths)
    claims = {c.name: c for s in specs for c in s.claims}
    depth = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
    one_d, one_l = claims["the pathways beat the depth baseline"], claims["the pathways beat the lumen baseline"]
    assert (one_d.better, one_d.than, one_d.metrics) == (("simple_pathways", "softennet"), ("baseline_depth",), depth)
    assert (one_l.better, one_l.than, one_l.metrics) == (("simple_pathways", "softennet"), ("baseline_lumen",),
                                                         ("lumen_iou", "mean_iou"))
    two = claims["PAC beats simple pathways"]
    assert (two.better, two.than) == (("softennet",), ("simple_pathways",))
    three, four = claims["learned task weights beat each fixed pair"], claims["the alpha schedule beats each fixed alpha"]
    fixed_weights = [v for v in specs[1].variants if v.config.loss.weighting == "fixed" and v.seed == specs[1].seeds[0]]
    assert three.than == tuple(v.label for v in fixed_weights) and len(three.than) == 4
    fixed_alphas = [v for v in specs[2].variants if v.config.alpha.mode == "fixed" and v.seed == specs[2].seeds[0]]
    assert four.than == tuple(v.label for v in fixed_alphas) == ("alpha=0.0001", "alpha=0.001", "alpha=0.01",
                                                                  "alpha=0.1", "alpha=1.0")
    for spec_, claim in ((specs[1], three), (specs[2], four)):
        assert claim.better == ("softennet",) and spec_.variant("softennet", spec_.seeds[0]).config.loss.weighting == "learned"
    assert len(one_d.comparisons()) == 14 and one_d.comparisons()[0] == ("simple_pathways", "baseline_depth", "abs_rel")
    # one primary metric per claim: abs_rel for depth, lumen IoU for the lumen, rmse where the table ranks by it
    assert [(c.primary, c.name) for c in (one_d, one_l, two, three, four)] == [
        ("abs_rel", one_d.name), ("lumen_iou", one_l.name), ("abs_rel", two.name), ("rmse", three.name),
        ("rmse", four.name)]
    margins = [c.margin for c in (one_d, one_l, two, three, four)]
    assert margins == ([0.01, 0.03, 0.01, 0.1, 0.1] if paths is PHANTOM else [None] * 5)


def test_every_phantom_claim_declares_a_primary_metric_and_a_margin_with_a_rationale():
    for path in sorted(p for p in (REPO / "sweeps" / "phantom").glob("*.yaml") if p.name != "base.yaml"):
        text = path.read_text()
        for spec_ in load_sweeps([path]):
            for claim in spec_.claims:
                assert claim.margin is not None and claim.margin > 0, (path, claim.name)
        for line in text.splitlines():
            if line.strip().startswith(("primary:", "margin:")):
                assert "#" in line and len(line.split("#", 1)[1].strip()) > 20, (path, line)  # the why, on the line


CLAIM = {"name": "PAC beats simple", "better": "soft", "than": "simple", "metrics": ["abs_rel", "lumen_iou"]}
CLAIM_ROWS = [{"label": "soft"}, {"label": "simple", "overrides": {"model.pathway": "conv"}},
              {"label": "lumen_only", "overrides": {"model.tasks": ["lumen"], "model.pathway": "none"}},
              {"label": "a", "overrides": {"alpha.mode": "fixed"}, "grid": {"alpha.value": [0.1, 1.0]}}]


def test_claims_accept_lists_and_expanded_labels_and_enter_the_spec_hash(tmp_path):
    plain = load_sweep(spec(tmp_path, "plain.yaml", variants=CLAIM_ROWS))
    claimed = load_sweep(spec(tmp_path, "plain.yaml", variants=CLAIM_ROWS, claims=[
        CLAIM, {"name": "schedule", "better": "soft", "than": ["a/alpha=0.1", "a/alpha=1"], "metrics": ["rmse"]}]))
    assert [v.id for v in plain.variants] == [v.id for v in claimed.variants]  # claims change no run
    assert plain.spec_hash != claimed.spec_hash  # but what the report says
    assert plain.claims == []
    first, second = claimed.claims
    assert (first.better, first.than, first.metrics) == (("soft",), ("simple",), ("abs_rel", "lumen_iou"))
    assert (first.primary, first.margin) == ("abs_rel", None)  # default: the first metric, no margin
    assert second.comparisons() == [("soft", "a/alpha=0.1", "rmse"), ("soft", "a/alpha=1", "rmse")]


def test_a_claims_primary_metric_and_margin_are_read_and_enter_the_spec_hash(tmp_path):
    def load(**change):
        return load_sweep(spec(tmp_path, "p.yaml", variants=CLAIM_ROWS, claims=[{**CLAIM, **change}]))

    declared = load(primary="lumen_iou", margin=0.03)
    assert (declared.claims[0].primary, declared.claims[0].margin) == ("lumen_iou", 0.03)
    assert load(margin=1).claims[0].margin == 1.0 and isinstance(load(margin=1).claims[0].margin, float)
    hashes = {load().spec_hash, load(primary="lumen_iou").spec_hash, load(margin=0.01).spec_hash,
              load(margin=0.02).spec_hash}
    assert len(hashes) == 4  # each changes what the report says


_WHERE = r"s\.yaml: claims\[0\] \('PAC beats simple'\)"
BAD_CLAIMS = [
    ({"than": "simpel"}, _WHERE + r"\.than: unknown variant label 'simpel': "
                                  r"expected one of soft, simple, lumen_only, a/alpha=0\.1, a/alpha=1$"),
    ({"better": ["soft", "a/alpha=0.5"]}, _WHERE + r"\.better: unknown variant label 'a/alpha=0\.5'"),
    ({"metrics": ["abs_rel", "psnr"]}, _WHERE + r"\.metrics: unknown metric 'psnr': expected one of abs_rel"),
    ({"metrics": ["scale_median"]}, _WHERE + r"\.metrics: scale_median has no direction"),
    ({"than": "lumen_only"}, _WHERE + r"\.metrics: abs_rel needs the depth task, which row 'lumen_only' does not have"),
    ({"than": ["simple", "soft"]}, _WHERE + r": row 'soft' is in both better and than"),
    ({"than": []}, _WHERE + r"\.than: empty list: expected a variant label or a list of labels"),
    ({"metrics": []}, _WHERE + r"\.metrics: empty list: expected at least one metric"),
    ({"metrics": ["rmse", "rmse"]}, _WHERE + r"\.metrics: metric listed twice"),
    ({"versus": "simple"}, r"s\.yaml: claims\[0\]\.versus: unknown key"),
    ({"metrics": "rmse"}, r"s\.yaml: claims\[0\]\.metrics: Input should be a valid list"),
    ({"primary": "rmse"}, _WHERE + r"\.primary: 'rmse' is not one of the claim's metrics: expected one of "
                                   r"abs_rel, lumen_iou$"),
    ({"margin": 0}, _WHERE + r"\.margin: 0: expected a number > 0, the smallest difference"),
    ({"margin": -0.01}, _WHERE + r"\.margin: -0\.01: expected a number > 0"),
    ({"margin": "small"}, _WHERE + r"\.margin: 'small': expected a number > 0"),
    ({"margin": True}, _WHERE + r"\.margin: True: expected a number > 0"),
    ({"margin": float("inf")}, _WHERE + r"\.margin: inf: expected a number > 0"),
]


@pytest.mark.parametrize("change,message", BAD_CLAIMS, ids=[m[-40:] for _, m in BAD_CLAIMS])
def test_claim_errors_name_the_file_and_the_claim(tmp_path, change, message):
    path = spec(tmp_path, variants=CLAIM_ROWS, claims=[{**CLAIM, **change}])
    with pytest.raises(SweepError, match=message):
        load_sweep(path)


def test_claim_names_are_unique(tmp_path):
    path = spec(tmp_path, variants=CLAIM_ROWS, claims=[CLAIM, dict(CLAIM, metrics=["rmse"])])
    with pytest.raises(SweepError, match=r"s\.yaml: claims\[1\] \('PAC beats simple'\)\.name: duplicate claim name"):
        load_sweep(path)


def test_cli_plan_json_lists_the_shared_variant_once(capsys, tmp_path):
    rc = main(["sweep", "plan", *map(str, PAPER), "--json", "--store", str(tmp_path / "runs")])
    assert rc == 0
    rows = json.loads(capsys.readouterr().out)
    assert all({"id", "label", "state"} <= set(r) for r in rows)
    soft = [r for r in rows if r["label"] == "softennet"]
    assert len(soft) == 1
    assert soft[0]["labels"] == ["paper-table1:softennet", "paper-table2:softennet", "paper-table3:softennet"]
    assert len(rows) == len({r["id"] for r in rows}) == 14
    assert {r["state"] for r in rows} == {"pending"}
    assert not (tmp_path / "runs").exists()  # plan writes nothing


# ---------------------------------------------------------------------------------------------
# data root: env interpolation and --data-root


def write_ucl(root, sequences=("T1_L1_1", "T1_L3_2"), frames=3):
    """A tiny UCL 2019 folder: ``C_<seq>_resized/FrameBuffer_NNNN.png`` + 8-bit ``Depth_NNNN.png``
    (T1_L3_2 is a test sequence of the published split, T1_L1_1 a training one)."""
    import numpy as np

    from softennet.data.images import write_png

    rng = np.random.default_rng(0)
    for name in sequences:
        for i in range(frames):
            write_png(root / f"C_{name}_resized" / f"FrameBuffer_{i:04d}.png", rng.integers(0, 255, (8, 8, 3), np.uint8))
            write_png(root / f"C_{name}_resized" / f"Depth_{i:04d}.png", rng.integers(1, 255, (8, 8, 1), np.uint8))
    return root


def test_env_interpolation_and_unset_variable(tmp_path, monkeypatch):
    monkeypatch.setenv("SOFTENNET_UCL2019", str(tmp_path))
    s = load_sweep(PAPER[0])
    assert s.variants[0].config.data.root == str(tmp_path) and s.unset_env == []
    with pytest.raises(UserError, match=r"(?s)data check failed, nothing was launched:\n"
                       rf"data.root {tmp_path} \(ucl2019\): data folder is empty\n  used by: paper-table1:baseline_depth"):
        preflight([s])  # the folder exists but holds nothing
    write_ucl(tmp_path)
    checks = preflight([s])
    assert [(c.sequences, c.frames, c.splits) for c in checks] == [(2, 6, {"train": 1, "val": 0, "test": 3})]
    ids = [v.id for v in s.variants]
    monkeypatch.delenv("SOFTENNET_UCL2019")
    s2 = load_sweep(PAPER[0])
    assert s2.variants[0].config.data.root is None
    assert s2.unset_env == [("base.data.root", "SOFTENNET_UCL2019")]
    assert [v.id for v in s2.variants] == ids  # data.root is not part of the id
    with pytest.raises(UserError, match=r"table1.yaml: baseline_depth: data.root: not set "
                       r"for dataset ucl2019 \(set SOFTENNET_UCL2019 or pass --data-root\)"):
        preflight([s2])
    with_data_root([s2], tmp_path / "nowhere")
    with pytest.raises(UserError, match=r"data.root .*nowhere \(ucl2019\): data folder does not exist"):
        preflight([s2])
    with_data_root([s2], tmp_path)
    preflight([s2])
    assert [v.id for v in s2.variants] == ids


def test_env_default(tmp_path, monkeypatch):
    monkeypatch.delenv("SWEEP_TEST_ROOT", raising=False)
    s = load_sweep(spec(tmp_path, base={"extends": "cpu", "data": {"root": "${SWEEP_TEST_ROOT:-/data/x}"}},
                        variants=[{"label": "a"}]))
    assert s.variants[0].config.data.root == "/data/x"


# ---------------------------------------------------------------------------------------------
# validation: each error names the file, the key path and what was expected; nothing runs


BAD = [
    ({"bogus": 1, "variants": [{"label": "a"}]}, r"s\.yaml: bogus: unknown key"),
    ({"variants": [{"label": "a", "overrides": {"model.pathwya": "pac"}}]},
     r"s\.yaml: variants\[0\] \(a\): model\.pathwya: unknown key"),
    ({"variants": [{"label": "a", "overrides": {"train.epochs": "many"}}]},
     r"s\.yaml: variants\[0\] \(a\): train\.epochs: .*valid integer.*'many'"),
    ({"variants": [{"label": "a", "overrides": {"model.pathway": "pak"}}]},
     r"s\.yaml: variants\[0\] \(a\): model\.pathway: unknown pathway kind 'pak': "
     r"expected one of none, conv, pac \(got 'pak'\)"),
    ({"seeds": "zero", "variants": [{"label": "a"}]}, r"s\.yaml: seeds: Input should be a valid list"),
    ({"retries": -1, "variants": [{"label": "a"}]}, r"s\.yaml: retries: Input should be greater than or equal to 0"),
    ({"variants": [{"label": "a", "lable": "b"}]}, r"s\.yaml: variants\[0\]\.lable: unknown key"),
    ({"variants": [{"label": "w", "zip": {"loss.w_depth": [1, 2, 3], "loss.w_lumen": [1, 2]}}]},
     r"s\.yaml: variants\[0\]\.zip: lists of unequal length \(loss\.w_depth has 3, loss\.w_lumen has 2\): "
     r"expected equal lengths"),
    ({"zip": {"loss.w_depth": [1], "loss.w_lumen": [1, 2]}}, r"s\.yaml: zip: lists of unequal length"),
    ({"grid": {}}, r"s\.yaml: grid: empty grid: expected at least one dotted key"),
    ({"variants": [{"label": "a", "grid": {"alpha.value": []}}]},
     r"s\.yaml: variants\[0\]\.grid\.alpha\.value: empty list: expected at least one value"),
    ({"variants": [{"label": "a", "grid": {"alpha.value": 1.0}}]},
     r"s\.yaml: variants\[0\]\.grid\.alpha\.value: Input should be a valid list"),
    ({"variants": [{"label": "a"}, {"label": "b"}, {"label": "a"}]},
     r"s\.yaml: variants\[2\]\.label: duplicate variant label 'a' \(also variants\[0\]\): expected unique labels"),
    ({"variants": [{"label": "x", "grid": {"alpha.value": [1, 1]}}]},
     r"s\.yaml: variants\[0\]\.label: duplicate variant label 'x/alpha=1'"),
    ({"variants": []}, r"s\.yaml: variants: empty list"),
    ({"variants": [{"display": "no label"}]}, r"s\.yaml: variants\[0\]\.label: missing: expected a label"),
    ({"variants": [{"label": "{nope}", "grid": {"alpha.value": [1]}}]},
     r"s\.yaml: variants\[0\]\.label: unknown placeholder \{nope\}: expected one of the axis keys"),
    ({"select": {"metric": "accuracy"}, "variants": [{"label": "a"}]},
     r"s\.yaml: select\.metric: .*unknown metric 'accuracy': expected one of abs_rel, sq_rel"),
    ({"select": {"metric": "rmse", "mode": "lowest"}, "variants": [{"label": "a"}]},
     r"s\.yaml: select\.mode: Input should be 'min' or 'max'"),
    ({"report": {"title": "t", "colour": "red"}, "variants": [{"label": "a"}]}, r"s\.yaml: report\.colour: unknown key"),
    ({"report": {"columns": ["rmse", "psnr"]}, "variants": [{"label": "a"}]},
     r"s\.yaml: report\.columns\[1\]: .*unknown metric 'psnr': expected one of abs_rel"),
    ({"select": {"metric": "scale_median"}, "variants": [{"label": "a"}]},
     r"s\.yaml: select: .*scale_median has no direction .*give select\.mode, min or max"),
    ({"report": {"reference": "table9"}, "variants": [{"label": "a"}]},
     r"s\.yaml: report\.reference: Input should be 'table1', 'table2' or 'table3'"),
    ({"report": {"reference": "table1"}, "variants": [{"label": "a", "paper_row": "SoftEnNett"}]},
     r"s\.yaml: variants\[0\]\.paper_row: 'SoftEnNett' is not a row of reference table1: expected one of"),
    ({"resources": {"num_gpus": -1}, "variants": [{"label": "a"}]}, r"s\.yaml: resources\.num_gpus: Input should be greater"),
    ({"grid": {"alpha.value": [1]}, "variants": [{"label": "a", "overrides": {"alpha.value": 2}}]},
     r"s\.yaml: variants\[0\]: alpha\.value: also a top-level grid/zip axis"),
    ({"seeds": [0, 0], "variants": [{"label": "a"}]}, r"s\.yaml: seeds: duplicates in \[0, 0\]"),
    ({"seeds": [0], "variants": [{"label": "a", "overrides": {"seed": 3}}]}, r"s\.yaml: variants\[0\]: seed: set by seeds"),
    ({"variants": [{"label": "a", "grid": {"alpha.value": [1]}, "zip": {"alpha.value": [1]}}]},
     r"s\.yaml: variants\[0\]\.grid/zip: key alpha\.value is in both"),
]


@pytest.mark.parametrize("fields,message", BAD, ids=[m[:40] for _, m in BAD])
def test_validation_errors_name_file_key_and_expectation(tmp_path, fields, message):
    path = spec(tmp_path, **fields)
    with pytest.raises(SweepError, match=message):
        load_sweep(path)


def test_base_errors(tmp_path):
    with pytest.raises(SweepError, match=r"s\.yaml: base: .*nope\.yaml: file does not exist"):
        load_sweep(spec(tmp_path, base="nope.yaml", variants=[{"label": "a"}]))
    with pytest.raises(SweepError, match=r"s\.yaml: base: nopreset: neither a preset"):
        load_sweep(spec(tmp_path, base="nopreset", variants=[{"label": "a"}]))
    write(tmp_path / "a.yaml", {"extends": "b.yaml"})
    write(tmp_path / "b.yaml", {"extends": "a.yaml"})
    with pytest.raises(SweepError, match=r"s\.yaml: base: .*a\.yaml: extends cycle: .*a\.yaml -> .*b\.yaml -> .*a\.yaml"):
        load_sweep(spec(tmp_path, base="a.yaml", variants=[{"label": "a"}]))
    with pytest.raises(SweepError, match=r"s\.yaml: base: train\.epoch: unknown key"):
        load_sweep(spec(tmp_path, base={"extends": "cpu", "train": {"epoch": 3}}, variants=[{"label": "a"}]))
    with pytest.raises(SweepError, match=r"s\.yaml: base: missing"):
        load_sweep(write(tmp_path / "s.yaml", {"variants": [{"label": "a"}]}))


def test_spec_file_errors(tmp_path):
    with pytest.raises(SweepError, match=r"missing\.yaml: sweep spec file does not exist"):
        load_sweep(tmp_path / "missing.yaml")
    with pytest.raises(SweepError, match=r"bad\.yaml: not valid YAML"):
        load_sweep(write(tmp_path / "bad.yaml", "base: [cpu\n"))
    with pytest.raises(SweepError, match=r"list\.yaml: expected a mapping at the top level, got list"):
        load_sweep(write(tmp_path / "list.yaml", "- 1\n"))
    cfg = write(tmp_path / "cfg.yaml", {"extends": "cpu", "train": {"epochs": 1}})
    with pytest.raises(SweepError, match=r"cfg\.yaml: base: missing: .*looks like a configuration file"):
        load_sweep(cfg)
    a = spec(tmp_path, name="one/s.yaml", variants=[{"label": "a"}])
    b = spec(tmp_path, name="two/s.yaml", variants=[{"label": "a"}])
    with pytest.raises(SweepError, match=r"two/s\.yaml: name: 's' is also the name of .*one/s\.yaml"):
        load_sweeps([a, b])


def test_cli_refuses_a_bad_spec_before_launching_anything(tmp_path, capsys):
    good = spec(tmp_path, name="good.yaml", variants=[{"label": "a"}])
    bad = spec(tmp_path, name="bad.yaml", variants=[{"label": "a", "overrides": {"train.epochs": "x"}}])
    store = tmp_path / "runs"
    rc = main(["sweep", "run", str(good), str(bad), "--store", str(store), "--executor", "inline"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "bad.yaml: variants[0] (a): train.epochs" in err
    assert not store.exists()
