"""softennet.api (``import softennet as sn``): runs, frames and claims as DataFrames, the CLI's
selection rules, sweeps and reports from code, load_model, the MLflow export, and docs/api.md's
worked analysis run against a small store.

One run is trained for real (through ``sn.run_sweeps``); the Table III store of the analysis is
made of run folders holding that run's log and environment, each with its own configuration and
the per-frame metrics (tests/conftest.py's ``write_frames``) of known table values."""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import statistics
import subprocess
import sys
import warnings
from pathlib import Path
from typing import NamedTuple

import pytest

import softennet as sn
from softennet import api
from softennet.cli import main
from softennet.config import dump_yaml, flatten, to_dict
from softennet.errors import UserError
from softennet.fingerprint import code_digest, read_run_fingerprint, run_fingerprint, write_run_fingerprint
from softennet.report.run_frames import MissingFramesWarning
from softennet.sweep.run_table import RUN_COLUMNS
from softennet.sweep.spec import load_sweep
from softennet.sweep.store import RunStore

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "api.md"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
N_FRAMES = 6
SEEDS = (0, 1, 2)
ALPHAS = (0.0001, 0.01, 1.0)
LABELS = tuple(f"alpha={a}" for a in ALPHAS) + ("softennet",)
# the table values of each (row, seed): rmse by row plus a seed offset; abs_rel, a1 and lumen_iou follow
RMSE = {"alpha=0.0001": 1.30, "alpha=0.01": 1.20, "alpha=1.0": 1.50, "softennet": 1.10}
IOU = {"alpha=0.0001": 0.800, "alpha=0.01": 0.810, "alpha=1.0": 0.700, "softennet": 0.820}
SEED_OFFSET = {0: 0.0, 1: 0.04, 2: -0.02}


def values(label: str, seed: int) -> dict:
    rmse = RMSE[label] + SEED_OFFSET[seed]
    return {"abs_rel": round(rmse / 10, 6), "rmse": rmse, "a1": round(0.9 - (rmse - 1) / 5, 6),
            "lumen_iou": round(IOU[label] + SEED_OFFSET[seed] / 10, 3)}


TABLE3_VARIANTS = [
    {"label": "alpha={alpha}", "display": "{alpha}", "overrides": {"alpha.mode": "fixed"},
     "grid": {"alpha.value": list(ALPHAS)}},
    {"label": "softennet", "display": "schedule"},
]
TABLE3_CLAIMS = [{"name": "the alpha schedule beats each fixed alpha", "better": "softennet",
                  "than": list(LABELS[:3]), "metrics": ["rmse", "lumen_iou"]}]


class Trained(NamedTuple):
    spec: Path
    df: object  # what sn.run_sweeps returned


class Table3(NamedTuple):
    spec: Path
    root: Path  # the run store
    ids: dict  # (label, seed) -> run id


@pytest.fixture(scope="module")
def trained(tmp_path_factory, tiny_sweep, phantom_cache):
    """One two-task run of the toy configuration, trained by ``sn.run_sweeps`` (inline). Its pathways
    are plain convolutions: no PAC kernel to build for a test of the API."""
    folder = tmp_path_factory.mktemp("api-trained")
    spec = tiny_sweep(folder, [{"label": "simple", "display": "Simple Pathways", "overrides": {"model.pathway": "conv"}}],
                      name="trained", store="runs",
                      base_overrides={"data.cache_dir": str(phantom_cache)})
    return Trained(spec, sn.run_sweeps(spec, executor="inline", quiet=True))


def _fill(run_dir: Path, v, template: Path, write_frames, i: int) -> None:
    """A finished run of variant ``v``: the template's log and environment, ``v``'s configuration,
    metrics.json and metrics_frames.csv of :func:`values`, status and fingerprint."""
    run_dir.mkdir(parents=True)
    for name in ("metrics.jsonl", "env.json"):
        shutil.copy(template / name, run_dir / name)
    (run_dir / "config.yaml").write_text(dump_yaml(v.config))
    table = values(v.label, v.seed)
    (run_dir / "metrics.json").write_text(json.dumps({**table, "n_frames": N_FRAMES}))
    write_frames(run_dir, table, seed=i, n_frames=N_FRAMES)
    (run_dir / "status.json").write_text(json.dumps({"state": "done", "attempts": 1, "wall_s": 10.0 + i,
                                                     "finished": "2026-01-02T03:04:05+0000"}))
    write_run_fingerprint(run_dir, run_fingerprint(v.config))


@pytest.fixture(scope="module")
def table3(tmp_path_factory, tiny_sweep, trained, write_frames, phantom_cache):
    """A Table III of the toy configuration (three fixed alphas and the schedule, seeds 0-2): 12
    finished runs, registered in the store's index. Read it only (copy it to change it)."""
    folder = tmp_path_factory.mktemp("api-table3")
    spec_path = tiny_sweep(folder, TABLE3_VARIANTS, name="phantom-table3", seeds=list(SEEDS), store="runs",
                           base_overrides={"data.cache_dir": str(phantom_cache)},
                           report={"title": "Table III", "columns": ["rmse", "a1", "lumen_iou"]}, claims=TABLE3_CLAIMS)
    spec = load_sweep(spec_path)
    store = RunStore(folder / "runs")
    template = Path(trained.df["run_dir"][0])
    for i, v in enumerate(spec.variants):
        _fill(store.run_dir(v.id), v, template, write_frames, i)
    store.register([spec])
    return Table3(spec_path, store.root, {(v.label, v.seed): v.id for v in spec.variants})


def _copy(table3: Table3, tmp_path: Path) -> Table3:
    """A copy of the Table III folder (spec and store) that a test may change."""
    dest = tmp_path / "copy"
    shutil.copytree(table3.spec.parent, dest)
    return Table3(dest / table3.spec.name, dest / "runs", table3.ids)


# ---------------------------------------------------------------------------------------------
# runs


def test_runs_gives_one_row_per_run_with_its_config_and_metrics(table3):
    df = sn.runs(table3.spec)
    spec = load_sweep(table3.spec)
    assert len(df) == 12 and list(df.columns[:len(RUN_COLUMNS)]) == list(RUN_COLUMNS)
    assert list(df["id"]) == [v.id for v in spec.variants]
    env = json.loads((table3.root / df["id"][0] / "env.json").read_text())
    for i, (v, row) in enumerate(zip(spec.variants, df.to_dict("records"))):
        assert (row["sweep"], row["label"], row["key"], row["seed"]) == ("phantom-table3", v.label, v.key, v.seed)
        assert row["state"] == "done" and row["stale"] is False and row["error"] is None
        assert row["wall_s"] == 10.0 + i and row["precision"] == env["precision"]["name"]
        assert row["code_digest"] == code_digest() == read_run_fingerprint(table3.root / v.id)["code"]["digest"]
        for name, value in values(v.label, v.seed).items():
            assert row[name] == value, name
        config = flatten(to_dict(v.config))
        for key in ("alpha.mode", "alpha.value", "loss.w_depth", "train.epochs", "model.pathway"):
            assert row[key] == config[key], key
        assert row["model.tasks"] == ("depth", "lumen")
    assert set(df.loc[df["label"] == "alpha=0.01", "alpha.value"]) == {0.01}
    assert set(df.loc[df["label"] == "softennet", "alpha.mode"]) == {"geometric"}


def test_runs_of_a_store_are_labelled_from_its_index(table3):
    from_store = sn.runs(table3.root)
    from_spec = sn.runs(table3.spec)
    assert sorted(from_store["id"]) == sorted(from_spec["id"])
    labels = dict(zip(from_spec["id"], zip(from_spec["sweep"], from_spec["label"], from_spec["seed"])))
    assert dict(zip(from_store["id"], zip(from_store["sweep"], from_store["label"], from_store["seed"]))) == labels
    assert from_store["display"].isna().all()  # only the sweep file knows the display names
    assert list(sn.runs(table3.root, columns=["id", "rmse"]).columns) == ["id", "rmse"]


@pytest.mark.parametrize("options, flags", [
    ({"only": "alpha=1.0"}, ["--only", "alpha=1.0"]),
    ({"only": ["softennet", "alpha=0.0*"], "seeds": [0, 2]}, ["--only", "softennet,alpha=0.0*", "--seeds", "0,2"]),
    ({"seeds": "1"}, ["--seeds", "1"]),
    ({"set": {"train.epochs": 2}, "only": "softennet"}, ["--set", "train.epochs=2", "--only", "softennet"]),
    ({"set": ["loss.w_depth=0.5"], "seeds": 5}, ["--set", "loss.w_depth=0.5", "--seeds", "5"]),
])
def test_the_selection_is_the_command_lines(table3, capsys, options, flags):
    assert main(["sweep", "plan", str(table3.spec), "--json", *flags]) == 0
    cli = json.loads(capsys.readouterr().out)
    planned = sn.plan(table3.spec, **options)
    listed = sn.runs(table3.spec, **options)
    assert list(planned["id"]) == [r["id"] for r in cli] == list(listed["id"])
    assert list(planned["state"]) == [r["state"] for r in cli] == list(listed["state"])
    finished = {rid for rid in table3.ids.values()}
    assert list(listed["state"] == "done") == [rid in finished for rid in listed["id"]]
    assert list(planned["will_train"]) == [state != "done" for state in planned["state"]]


def test_stale_selects_the_runs_trained_by_other_code(table3, tmp_path):
    copy = _copy(table3, tmp_path)
    rid = copy.ids[("alpha=0.01", 1)]
    path = copy.root / rid / "fingerprint.json"
    recorded = json.loads(path.read_text())
    recorded["code"]["digest"] = "0" * 16
    path.write_text(json.dumps(recorded))
    assert list(sn.runs(copy.spec, stale=True)["id"]) == [rid]
    rest = sn.runs(copy.spec, stale=False)
    assert len(rest) == 11 and rid not in set(rest["id"])
    assert "code changed" in sn.runs(copy.spec, stale=True)["stale_reason"][0]


def test_errors_name_what_exists(table3, tmp_path):
    with pytest.raises(UserError, match=r"table33\.yaml: no such sweep spec file or run store \(sweep specs in "
                                        r".*: phantom-table3\.yaml\)"):
        sn.runs(table3.spec.parent / "table33.yaml")
    with pytest.raises(UserError, match=r"unknown label 'nope': expected one of alpha=0\.0001, alpha=0\.01, "
                                        r"alpha=1\.0, softennet"):
        sn.runs(table3.spec, only="nope")
    with pytest.raises(UserError, match=r"runs: unknown column 'rmsee'; the columns are: id, sweep, .*alpha\.value"):
        sn.runs(table3.spec, columns=["id", "rmsee"])
    with pytest.raises(UserError, match=r"no label 'nope' in sweep phantom-table3 \(labels: alpha=0\.0001@seed=0"):
        sn.frames("phantom-table3:nope", store=table3.root)
    with pytest.raises(UserError, match=r"no sweep 'table9' .*\(sweeps: phantom-table3\)"):
        sn.load_model("table9:softennet", store=table3.root)
    with pytest.raises(UserError, match="set/only/seeds change a sweep's runs: give sweep spec files"):
        sn.runs(table3.root, set={"train.epochs": 2})
    with pytest.raises(UserError, match="--seeds x: expected comma-separated integers"):
        sn.runs(table3.spec, seeds="x")
    with pytest.raises(UserError, match="run store does not exist"):
        sn.runs(store=tmp_path / "no-store")
    with pytest.raises(UserError, match="claims: give sweep spec files"):
        sn.claims(table3.root)
    with pytest.raises(UserError, match="unknown key"):
        sn.runs(table3.spec, set={"train.epochz": 2})


# ---------------------------------------------------------------------------------------------
# frames and claims


def test_frames_are_each_runs_rows_after_its_names(table3):
    df = sn.runs(table3.spec)
    frames = sn.frames(df)
    assert len(frames) == 12 * N_FRAMES
    assert list(frames.columns[:6]) == ["id", "sweep", "label", "seed", "sequence", "index"]
    for row in df.to_dict("records"):
        mine = frames[frames["id"] == row["id"]]
        assert len(mine) == N_FRAMES and set(mine["label"]) == {row["label"]} and set(mine["seed"]) == {row["seed"]}
        assert math.isclose(mine["rmse"].mean(), row["rmse"], rel_tol=1e-12)
        counts = mine[["lumen_tp", "lumen_fp", "lumen_fn"]].sum()
        assert abs(counts["lumen_tp"] / counts.sum() - row["lumen_iou"]) < 1e-3
    one = sn.frames("phantom-table3:softennet@1", store=table3.root)
    assert len(one) == N_FRAMES and set(one["id"]) == {table3.ids[("softennet", 1)]} and set(one["seed"]) == {1}
    assert sn.frames(df.iloc[3])["id"].tolist() == [df["id"][3]] * N_FRAMES
    assert sn.frames([table3.root / df["id"][0]], columns=["id", "rmse"]).shape == (N_FRAMES, 2)


def test_frames_of_unfinished_runs_are_left_out_with_a_warning(table3):
    pending = sn.runs(table3.spec, seeds=[7], only="softennet")
    assert list(pending["state"]) == ["pending"]
    with pytest.warns(MissingFramesWarning, match=r"phantom-table3:softennet .*no metrics_frames\.csv \(state pending\)"):
        frames = sn.frames(pending)
    assert frames.empty and list(frames.columns[:6]) == ["id", "sweep", "label", "seed", "sequence", "index"]


def _plain(value):
    """A cell as JSON would hold it (NaN -> None, tuples -> lists, numpy scalars -> Python)."""
    value = json.loads(json.dumps(value, default=lambda o: o.item() if hasattr(o, "item") else list(o)))
    return None if isinstance(value, float) and math.isnan(value) else value


def test_claims_are_the_reports_records(table3, tmp_path):
    out = tmp_path / "report"
    assert main(["report", str(table3.spec), "--out", str(out), "--format", "json", "--no-figures",
                 "--qualitative-frames", "0"]) == 0
    written = json.loads((out / "report.json").read_text())
    claims = sn.claims(table3.spec)
    records = written["claims"]
    assert len(records) == 3 * 2 and not written["claims_not_evaluated"]
    assert len(claims) == len(records) and claims["evaluated"].all()
    assert claims.attrs["statistics"] == written["statistics"]
    for record, row in zip(records, claims.to_dict("records")):
        assert set(record) <= set(claims.columns)  # every field of the record is a column
        for key, value in record.items():
            got = _plain(row[key])
            assert got == pytest.approx(value) if isinstance(value, (float, list)) else got == value, key
        assert (row["ci_low"], row["ci_high"]) == tuple(record["ci"])
    assert list(claims["than"]) == [t for t in LABELS[:3] for _ in ("rmse", "lumen_iou")]
    softennet, fixed = values("softennet", 0), values("alpha=1.0", 0)
    assert softennet["rmse"] < fixed["rmse"]  # so the claim's rmse diff against alpha=1.0 is negative
    row = claims[(claims["than"] == "alpha=1.0") & (claims["metric"] == "rmse")].iloc[0]
    expected = statistics.mean(values("softennet", s)["rmse"] - values("alpha=1.0", s)["rmse"] for s in SEEDS)
    assert row["diff"] == pytest.approx(expected, abs=1e-9)


def test_claims_of_rows_without_frames_are_listed_as_not_evaluated(table3, tmp_path):
    copy = _copy(table3, tmp_path)
    for seed in SEEDS:
        (copy.root / copy.ids[("alpha=0.01", seed)] / "metrics_frames.csv").unlink()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        claims = sn.claims(copy.spec)
    skipped = claims[~claims["evaluated"]]
    assert list(skipped["than"]) == ["alpha=0.01", "alpha=0.01"] and skipped["reason"].notna().all()
    assert claims.loc[claims["evaluated"], "reason"].isna().all() and len(claims) == 6


def test_report_from_code_writes_what_the_command_writes(table3, tmp_path):
    report = sn.report(table3.spec, out=tmp_path / "rep", formats=("json",), figures=False, qualitative_frames=0)
    written = json.loads(report.files["json"].read_text())
    assert [t["name"] for t in written["tables"]] == ["phantom-table3"]
    assert [r["diff"] for r in written["claims"]] == pytest.approx(list(sn.claims(table3.spec)["diff"]))


def test_reading_the_store_never_imports_torch(table3):
    code = ("import sys; import softennet as sn; import softennet.api\n"
            "assert 'torch' not in sys.modules and 'pandas' not in sys.modules\n"
            f"df = sn.runs({str(table3.spec)!r}); fr = sn.frames(df); cl = sn.claims({str(table3.spec)!r})\n"
            f"st = sn.runs({str(table3.root)!r}); pl = sn.plan({str(table3.spec)!r})\n"
            f"smoke = sn.runs('sweeps/smoke.yaml', store={str(table3.root)!r})\n"  # the repository's smoke sweep
            "assert {'alpha.value', 'model.pathway', 'abs_rel'} <= set(smoke.columns), list(smoke.columns)\n"
            "print(len(df), len(fr), len(cl), len(st), len(pl), len(smoke), 'torch' in sys.modules)")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["12", str(12 * N_FRAMES), "6", "12", "12", "4", "False"]


# ---------------------------------------------------------------------------------------------
# training, models, the package's names


def test_run_sweeps_returns_the_final_states_and_trains_nothing_twice(trained):
    df = trained.df
    assert list(df["state"]) == ["done"] and list(df["outcome"]) == ["trained"]
    assert df.attrs["summary"]["trained"] == [df["id"][0]]
    metrics = json.loads((Path(df["run_dir"][0]) / "metrics.json").read_text())
    assert df["rmse"][0] == metrics["rmse"] and math.isfinite(metrics["rmse"])
    again = sn.run_sweeps(trained.spec, executor="inline", quiet=True)
    assert list(again["outcome"]) == ["already done"] and again.attrs["summary"]["trained"] == []
    assert list(sn.plan(trained.spec)["will_train"]) == [False]
    assert list(sn.plan(trained.spec, rerun="all")["will_train"]) == [True]


def test_load_model_gives_the_trained_network_in_eval_mode(trained):
    import torch

    from softennet.checkpoint import checkpoint_path, read_checkpoint

    row = trained.df.iloc[0]
    loaded = sn.load_model(row)
    assert not loaded.model.training and loaded.config.model.pathway == "conv"
    saved = read_checkpoint(checkpoint_path(row["run_dir"], "best")).model
    state = loaded.model.state_dict()
    assert set(saved) == set(state) and all(torch.equal(saved[k], state[k]) for k in saved)
    with torch.no_grad():
        out = loaded.model(torch.rand(1, 3, 32, 32))
    assert out["lumen_logits"].shape[-2:] == (32, 32) and out["disp"][0].shape[-2:] == (32, 32)
    with pytest.raises(UserError, match="a DataFrame of 2 rows: expected one run"):
        sn.load_model(trained.df.loc[[0, 0]])
    assert sn.load_model(trained.df).path == loaded.path
    by_name = sn.load_model("trained:simple", store=Path(row["run_dir"]).parent, checkpoint="last")
    assert by_name.path.name == "last.pt" and by_name.config == loaded.config


def test_the_package_exposes_the_api_lazily():
    import softennet.deployment.export  # noqa: F401  (the submodules stay importable by import statements)
    from softennet.deployment.export import select_run  # noqa: F401
    from softennet.report.build import build_report  # noqa: F401

    assert sn.report is api.report and sn.export is api.export and sn.runs is api.runs
    assert sn.deployment.export.select_run is select_run  # the exporter module is no longer shadowed
    assert set(sn.API) <= set(dir(sn)) and set(sn.API) <= set(api.__all__)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        sn.nope


def test_export_refuses_a_run_and_a_sweep_together(table3):
    with pytest.raises(UserError, match="exactly one of the two"):
        sn.export(table3.spec, out="unused", run=table3.root / table3.ids[("softennet", 0)])
    with pytest.raises(UserError, match="do not apply with --run"):
        sn.export(out="unused", run=table3.root / table3.ids[("softennet", 0)], metric="rmse")


# ---------------------------------------------------------------------------------------------
# MLflow


def _search(uri: str):
    import mlflow

    before = mlflow.get_tracking_uri()
    mlflow.set_tracking_uri(uri)
    try:
        return mlflow.search_runs(experiment_names=["softennet"])
    finally:
        mlflow.set_tracking_uri(before)


def test_mlflow_export_reads_back_and_a_second_export_updates(table3, tmp_path, capsys):
    from mlflow.tracking import MlflowClient

    copy = _copy(table3, tmp_path)
    to = tmp_path / "mlruns"
    first = sn.export_mlflow(copy.spec, to=to, quiet=True)
    assert (first["created"], first["updated"], first["replaced"], first["skipped"]) == (12, 0, 0, 0)
    got = _search(first["tracking_uri"]).set_index("tags.softennet.run_id")
    ours = sn.runs(copy.spec).set_index("id")
    assert sorted(got.index) == sorted(ours.index)
    for rid, row in ours.iterrows():
        assert got.loc[rid, "metrics.abs_rel"] == row["abs_rel"] and got.loc[rid, "metrics.rmse"] == row["rmse"]
        assert got.loc[rid, "params.alpha.value"] == json.dumps(row["alpha.value"])
        assert got.loc[rid, "params.model.tasks"] == '["depth", "lumen"]'
        tags = {k: got.loc[rid, f"tags.{k}"] for k in ("sweep", "label", "seed", "code_digest", "stale")}
        assert tags == {"sweep": "phantom-table3", "label": row["label"], "seed": str(row["seed"]),
                        "code_digest": row["code_digest"], "stale": "false"}
    client = MlflowClient(tracking_uri=first["tracking_uri"])
    rid = copy.ids[("softennet", 2)]
    mlflow_id = got.loc[rid, "run_id"]
    log = [json.loads(line) for line in (copy.root / rid / "metrics.jsonl").read_text().splitlines()]
    curve = [(r["step"], r["total"]) for r in log if r["kind"] == "train"]
    assert curve and [(m.step, m.value) for m in client.get_metric_history(mlflow_id, "train/total")] == curve
    assert {a.path for a in client.list_artifacts(mlflow_id)} == {"config.yaml", "metrics.json", "metrics_frames.csv"}

    # the command line, a second time: the same MLflow runs, updated, with no duplicated history
    assert main(["runs", "export-mlflow", str(copy.spec), "--to", str(to), "--json"]) == 0
    second = json.loads(capsys.readouterr().out)
    assert (second["created"], second["updated"], second["replaced"]) == (0, 12, 0)
    again = _search(first["tracking_uri"])
    assert len(again) == 12 and set(again["run_id"]) == set(got["run_id"])
    assert len(client.get_metric_history(mlflow_id, "train/total")) == len(curve)

    # a run retrained since (new numbers) replaces its MLflow run; the count stays
    metrics_file = copy.root / rid / "metrics.json"
    metrics_file.write_text(json.dumps({**json.loads(metrics_file.read_text()), "rmse": 0.5}))
    third = sn.export_mlflow(copy.spec, to=to, quiet=True)
    assert (third["created"], third["updated"], third["replaced"]) == (0, 11, 1)
    final = _search(first["tracking_uri"]).set_index("tags.softennet.run_id")
    assert len(final) == 12 and final.loc[rid, "metrics.rmse"] == 0.5 and final.loc[rid, "run_id"] != mlflow_id


# ---------------------------------------------------------------------------------------------
# docs/api.md


def python_blocks(text: str) -> list[str]:
    """The ```python blocks of a Markdown page (```py blocks are examples that are not run)."""
    return re.findall(r"^```python\n(.*?)^```\s*$", text, flags=re.S | re.M)


def test_the_worked_analysis_of_docs_api_runs(table3, tmp_path, monkeypatch):
    blocks = python_blocks(DOC.read_text())
    assert len(blocks) == 5 and 'TABLE3 = "sweeps/phantom/table3.yaml"' in blocks[0]
    blocks[0] = blocks[0].replace('"sweeps/phantom/table3.yaml"', repr(str(table3.spec)))
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, str(DOC), "exec"), namespace)
    by_alpha, schedule = namespace["by_alpha"], namespace["schedule"]
    assert list(by_alpha.index) == list(ALPHAS)
    for alpha in ALPHAS:  # reference: an explicit loop over the values written into the store
        for metric in ("rmse", "lumen_iou"):
            seen = [values(f"alpha={alpha}", s)[metric] for s in SEEDS]
            assert by_alpha.loc[alpha, (metric, "mean")] == pytest.approx(statistics.mean(seen))
            assert by_alpha.loc[alpha, (metric, "std")] == pytest.approx(statistics.stdev(seen))
            assert by_alpha.loc[alpha, (metric, "count")] == len(SEEDS)
    assert schedule.loc["mean", "rmse"] == pytest.approx(statistics.mean(values("softennet", s)["rmse"] for s in SEEDS))
    assert (tmp_path / "table3_alpha.png").read_bytes()[:8] == PNG_MAGIC
    verdicts = set(namespace["claims"]["verdict"].dropna())  # None: a secondary comparison, no verdict
    assert len(namespace["claims"]) == 6 and verdicts and verdicts <= {"supported", "contradicted", "inconclusive"}
    assert namespace["iou"].index.nunique() == 12
    assert (namespace["iou"] - namespace["done"].set_index("id")["lumen_iou"]).abs().max() < 1e-3


def test_mlflow_export_to_a_sqlite_store_keeps_the_artifacts_beside_it(table3, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path / 'db' / 'mlflow.db'}"
    (tmp_path / "db").mkdir()
    result = sn.export_mlflow(table3.spec, to=uri, quiet=True)
    assert result["created"] == 12 and result["tracking_uri"] == uri
    got = _search(uri)
    assert len(got) == 12 and sorted(got["tags.softennet.run_id"]) == sorted(table3.ids.values())
    assert len(list((tmp_path / "db" / "mlartifacts").rglob("metrics_frames.csv"))) == 12
    assert not (tmp_path / "mlruns").exists()  # not MLflow's default folder of the working directory
