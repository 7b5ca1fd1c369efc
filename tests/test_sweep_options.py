"""Sweep commands' --set / --only / --seeds, the store resolved against the spec file, the data check
before launch, the driver's store marker, and the folder swap of a rerun (no training here)."""
import json
import os
from pathlib import Path

import pytest
import yaml

from softennet.cli import main
from softennet.errors import UserError
from softennet.sweep.spec import SweepError, SweepOptions, load_sweep, load_sweeps, store_root
from softennet.sweep.store import RunStore

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "sweeps" / "smoke.yaml"


def plan_json(capsys, *args) -> list[dict]:
    assert main(["sweep", "plan", *map(str, args), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


# ---------------------------------------------------------------------------------------------
# --set, --only, --seeds


def test_set_changes_every_variant_and_its_id_and_only_keeps_labels(capsys, tmp_path):
    base = plan_json(capsys, SMOKE, "--store", tmp_path)
    epochs2 = plan_json(capsys, SMOKE, "--store", tmp_path, "--set", "train.epochs=2")
    assert [r["label"] for r in epochs2] == [r["label"] for r in base]
    assert not {r["id"] for r in epochs2} & {r["id"] for r in base}
    spec = load_sweep(SMOKE, SweepOptions(overrides={"train.epochs": 2, "model.tasks": ["lumen"], "model.pathway": "none"}))
    assert {v.config.train.epochs for v in spec.variants} == {2}
    assert {tuple(v.config.model.tasks) for v in spec.variants} == {("lumen",)}  # --set wins over a variant's overrides
    assert spec.base_config.train.epochs == 2 and "train.epochs" not in spec.variants[0].overrides
    only = plan_json(capsys, SMOKE, "--store", tmp_path, "--only", "softennet")
    assert [(r["label"], r["id"]) for r in only] == [(r["label"], r["id"]) for r in base if r["label"] == "softennet"]
    two = plan_json(capsys, SMOKE, "--store", tmp_path, "--only", "baseline_*,softennet")
    assert [r["label"] for r in two] == ["baseline_depth", "baseline_lumen", "softennet"]


def test_set_and_only_errors_name_the_key_or_list_the_labels(capsys, tmp_path):
    for args, message in [
        (["--set", "train.epoch=2"], "--set: train.epoch: unknown key 'epoch' at train: expected one of epochs,"),
        (["--set", "nonsense"], "--set nonsense: expected KEY=VALUE"),
        (["--set", "train.epochs=two"], "train.epochs"),
        (["--set", "seed=3"], "--set seed: the seeds of a sweep are set with --seeds"),
        (["--only", "softnet"], "--only: unknown label 'softnet': expected one of baseline_depth, baseline_lumen, "
                                "simple_pathways, softennet"),
        (["--seeds", "0,x"], "--seeds 0,x: expected comma-separated integers"),
        (["--seeds", "1,1"], "--seeds: duplicates in [1, 1]"),
    ]:
        assert main(["sweep", "plan", str(SMOKE), "--store", str(tmp_path), *args]) == 2, args
        assert message in capsys.readouterr().err, args


def test_seeds_replace_the_specs_seeds_and_keep_the_ids_of_seeds_it_had(tmp_path):
    spec = tmp_path / "s.yaml"
    spec.write_text(yaml.safe_dump({"name": "s", "base": "cpu", "seeds": [0, 1], "variants": [{"label": "a"}]}))
    full = load_sweep(spec)
    one = load_sweep(spec, SweepOptions(seeds=(1,)))
    assert [(v.key, v.id) for v in one.variants] == [(v.key, v.id) for v in full.variants if v.seed == 1]
    assert one.partial and one.index_name == "s"
    more = load_sweep(spec, SweepOptions(seeds=(0, 1, 2)))
    assert [v.key for v in more.variants] == ["a@seed=0", "a@seed=1", "a@seed=2"]
    assert more.index_name == "s[seeds=0+1+2]" and not more.partial


def test_the_index_keeps_a_sweeps_own_entry_under_set_and_only(tmp_path):
    store = RunStore(tmp_path / "runs")
    store.register(load_sweeps([SMOKE]))
    own = store.index()["smoke"]
    assert len(own) == 4
    store.register(load_sweeps([SMOKE], SweepOptions(overrides={"train.epochs": 2})))
    store.register(load_sweeps([SMOKE], SweepOptions(only=("softennet",))))
    index = store.index()
    assert index["smoke"] == own  # --only merged into it, --set went elsewhere
    assert list(index["smoke[train.epochs=2]"]) == list(own) and index["smoke[train.epochs=2]"] != own


# ---------------------------------------------------------------------------------------------
# the store: relative to the spec file, created only by sweep run


def test_the_store_resolves_against_the_spec_file_not_the_working_folder(tmp_path, monkeypatch, capsys):
    folder = tmp_path / "project" / "sweeps"
    folder.mkdir(parents=True)
    spec = folder / "s.yaml"
    spec.write_text(yaml.safe_dump({"base": "cpu", "variants": [{"label": "a"}], "store": "../runs"}))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    loaded = load_sweep(os.path.relpath(spec, elsewhere))
    assert loaded.store == tmp_path / "project" / "runs"
    assert store_root([loaded]) == loaded.store
    assert store_root([loaded], "mine") == elsewhere / "mine"  # --store: relative to the working folder
    default = folder / "d.yaml"
    default.write_text(yaml.safe_dump({"base": "cpu", "variants": [{"label": "a"}]}))
    assert load_sweep(default).store == folder / "runs"
    with pytest.raises(SweepError, match="the sweeps name different stores"):
        store_root(load_sweeps([spec, default]))
    # status on a store that does not exist says so; plan notes it; neither creates it
    assert main(["sweep", "status", str(spec)]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'project' / 'runs'}: run store does not exist (named by " in err and "sweep run` creates it" in err
    assert main(["sweep", "plan", str(spec)]) == 0
    assert "does not exist yet" in capsys.readouterr().err
    assert not (tmp_path / "project" / "runs").exists()
    for command in (["report", str(spec), "--out", str(tmp_path / "r")], ["export", str(spec), "--out", str(tmp_path / "m")]):
        assert main(command) == 2
        assert "run store does not exist" in capsys.readouterr().err


def test_the_committed_specs_name_the_repository_store():
    specs = [p for p in REPO.joinpath("sweeps").rglob("*.yaml") if p.name != "base.yaml"]
    assert len(specs) >= 8
    assert {load_sweep(p).store for p in specs} == {REPO / "runs"}


# ---------------------------------------------------------------------------------------------
# data checked once before anything launches


def _spec(tmp_path, name, data, labels=("a", "b")) -> Path:
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump({"name": name, "base": {"extends": "cpu", "data": data},
                                    "variants": [{"label": lb, "overrides": {"seed": i}} for i, lb in enumerate(labels)],
                                    "store": "runs"}))
    return path


def test_a_bad_data_folder_is_one_error_naming_it_and_its_variants_and_nothing_launches(tmp_path, capsys):
    from softennet.data.images import write_png
    import numpy as np

    missing = _spec(tmp_path, "missing", {"dataset": "ucl2019", "root": str(tmp_path / "absent")})
    (tmp_path / "empty").mkdir()
    empty = _spec(tmp_path, "empty", {"dataset": "simcol3d", "root": str(tmp_path / "empty")}, labels=("c",))
    frames = tmp_path / "frames"
    write_png(frames / "f_0001.png", np.zeros((8, 8, 3), np.uint8))
    # hflip: another configuration (data.root is not part of the id: the same config would be the same run)
    other = _spec(tmp_path, "other", {"dataset": "ucl2019", "root": str(frames), "hflip": False}, labels=("d",))
    store = tmp_path / "store"
    rc = main(["sweep", "run", str(missing), str(empty), str(other), "--store", str(store), "--executor", "inline"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("data check failed, nothing was launched") == 1
    assert f"data.root {tmp_path / 'absent'} (ucl2019): data folder does not exist\n  used by: missing:a, missing:b" in err
    assert f"data.root {tmp_path / 'empty'} (simcol3d): data folder is empty\n  used by: empty:c" in err
    assert f"data.root {frames} (ucl2019): holds the frames layout, but data.dataset is ucl2019\n  used by: other:d" in err
    assert not store.exists()


def test_a_video_file_is_accepted_as_frames_data(tmp_path):
    from softennet.sweep.datacheck import preflight
    from tests.test_video import write_clip

    clip = write_clip(tmp_path / "clip.mp4")
    spec = _spec(tmp_path, "video", {"dataset": "frames", "root": str(clip), "cache_dir": str(tmp_path / "cache"),
                                     "test_sequences": [], "val_sequences": [],
                                     "camera": {"fx": 30, "fy": 30, "cx": 31.5, "cy": 23.5}})
    (check,) = preflight(load_sweeps([spec]))
    assert (check.sequences, check.frames) == (1, 12) and check.splits == {"train": 10, "val": 0, "test": 0}
    assert check.variants == ["video:a", "video:b"]


# ---------------------------------------------------------------------------------------------
# the driver's marker and a task whose view of the store differs


def test_a_task_that_cannot_see_the_drivers_store_fails_at_once_naming_node_path_and_fix(tmp_path):
    from softennet.sweep.lease import hostname
    from softennet.sweep.marker import check_marker, marker_path, remove_marker, write_marker
    from softennet.sweep.state import Outcome
    from softennet.sweep.worker import Task, run_task

    store = tmp_path / "shared"
    nonce = write_marker(store)
    assert check_marker(store, nonce) is None and marker_path(store, nonce).is_file()
    other_view = tmp_path / "node-local"  # the same path name seen from a node without the share
    result = run_task(Task(id="abc", store=str(other_view), config={}, label="a", marker=nonce))
    assert result.outcome == Outcome.NO_STORE
    assert result.error.startswith(f"StoreNotShared: node {hostname()}: the run store {other_view} is not the one")
    assert str(marker_path(other_view, nonce)) in result.error and "--store" in result.error
    assert not other_view.exists()  # nothing was created on the wrong side
    remove_marker(store, nonce)
    assert "is missing here" in check_marker(store, nonce)
    # a marker left by a driver that died (kill -9) goes with the next driver on this host
    dead = marker_path(store, "0" * 32)
    dead.write_text(json.dumps({"nonce": "0" * 32, "host": hostname(), "pid": 2 ** 22 + 1, "pid_start": "1"}))
    other = marker_path(store, "1" * 32)
    other.write_text(json.dumps({"nonce": "1" * 32, "host": "another-node", "pid": 1}))
    mine = write_marker(store)
    assert sorted(p.name for p in (store / ".markers").iterdir()) == sorted([f"{mine}.json", other.name])


def test_the_scheduler_records_a_task_that_saw_another_store_as_failed(tmp_path):
    from dataclasses import replace

    from softennet.sweep.executors import InlineExecutor
    from softennet.sweep.scheduler import run_sweeps

    class ElsewhereExecutor(InlineExecutor):
        """An inline executor whose tasks see the store at another path (a node without the share)."""

        def submit(self, task):
            super().submit(replace(task, store=str(tmp_path / "node-local")))

    spec_path = _spec(tmp_path, "s", {"dataset": "phantom"}, labels=("a",))
    specs = load_sweeps([spec_path])
    store = RunStore(tmp_path / "runs")
    summary = run_sweeps(specs, store, ElsewhereExecutor(), retries=0)
    rid = specs[0].variants[0].id
    assert summary.exit_code == 1 and list(summary.failed) == [rid]
    assert summary.failed[rid].error.startswith("StoreNotShared: node ")
    status = store.status(rid)
    assert status["state"] == "failed" and status["error"].startswith("StoreNotShared")
    assert "task could not see the run store" in (store.run_dir(rid) / "log.txt").read_text()
    assert not (tmp_path / "node-local").exists()
    assert not list((tmp_path / "runs" / ".markers").iterdir())  # the driver removed its marker


# ---------------------------------------------------------------------------------------------
# the swap of a rerun


@pytest.mark.parametrize("atomic", [True, False])
def test_exchange_dirs_swaps_two_folders(tmp_path, monkeypatch, atomic):
    from softennet import runfiles

    if not atomic:
        monkeypatch.setattr(runfiles, "_renameat2_exchange", lambda a, b: False)
    a, b = tmp_path / "new", tmp_path / "run"
    a.mkdir()
    b.mkdir()
    (a / "metrics.json").write_text("new")
    (b / "metrics.json").write_text("old")
    runfiles.exchange_dirs(a, b)
    assert (b / "metrics.json").read_text() == "new" and (a / "metrics.json").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["new", "run"]
