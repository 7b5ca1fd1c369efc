"""Runs of the store as MLflow runs (``softennet runs export-mlflow``). Needs ``mlflow`` (an optional extra).

Each finished or failed run becomes one MLflow run in one experiment (default ``softennet``):

- params: its resolved configuration, flattened to dotted keys (values as JSON, strings as they are);
- metrics: every numeric key of its ``metrics.json`` (the test metrics, at the run's last step), and
  the curves of its ``metrics.jsonl`` with their steps: ``train/<key>`` from the training lines
  (losses, alpha, lr, g1, g2, pairs/s), ``val/<key>`` from the evaluations;
- tags: ``softennet.run_id``, ``sweep`` and ``label`` (comma-separated when sweeps share the run),
  ``seed``, ``code_digest``, ``stale``, ``state``, ``commit``, and ``mlflow.runName`` (``sweep:key``);
- artifacts: ``config.yaml``, ``metrics.json`` and the per-frame ``metrics_frames.csv``.

Idempotent: the MLflow run carrying a run's ``softennet.run_id`` tag is updated, never duplicated.
Tags and artifacts are rewritten in place. MLflow keeps a metric's history (it cannot be rewritten),
so when the run's params or numbers changed (a ``--rerun`` retrained it) the old MLflow run is
deleted and a new one made; ``softennet.content`` (a digest of params and metrics) tells them apart.

``to``: a folder is MLflow's file store (``mlflow ui --backend-store-uri DIR``); MLflow 3 refuses that
store unless ``MLFLOW_ALLOW_FILE_STORE`` is set, which this module then sets for its own process.
Anything with a scheme (``sqlite:///mlflow.db``, ``http://host:5000``) is passed to MLflow as it is; a
new experiment in a SQLite store keeps its artifacts in ``mlartifacts/`` beside the database.
"""
from __future__ import annotations

import hashlib
import json
import os
from datetime import datetime
from pathlib import Path
from typing import Callable, Iterable, Optional, Union

from softennet.errors import UserError
from softennet.evaluation.frames_csv import FRAMES_FILE
from softennet.report.runs import read_history
from softennet.runfiles import read_json
from softennet.sweep.run_table import RUN_COLUMNS

RUN_ID_TAG = "softennet.run_id"
CONTENT_TAG = "softennet.content"
EXPORTED_STATES = {"done": "FINISHED", "failed": "FAILED"}
ARTIFACTS = ("config.yaml", "metrics.json", FRAMES_FILE)
CURVE_SKIP = ("kind", "epoch", "step")  # a log line's position, not a curve
BATCH = 100  # MLflow's limit on params and tags per log_batch call (and well under its metrics limit)


class MlflowExportError(UserError):
    """MLflow is missing, or the destination cannot be used."""


def _import_mlflow():
    try:
        import mlflow  # noqa: F401
        from mlflow.tracking import MlflowClient
    except ImportError:
        raise MlflowExportError("export-mlflow needs mlflow: pip install 'softennet[mlflow]' "
                                "(or pip install 'mlflow>=2')") from None
    return MlflowClient


def tracking_uri(to: Union[str, os.PathLike]) -> str:
    """The tracking URI of ``to``: a URI as given; a folder as MLflow's file store (absolute path)."""
    text = str(to)
    if "://" in text or text.startswith(("file:", "sqlite:", "databricks")):
        return text
    os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")
    return str(Path(text).expanduser().resolve())


# ---------------------------------------------------------------------------------------------
# what one run becomes


def _number(value) -> Optional[float]:
    """``value`` as a float metric, None when it is not a number (bools, strings, None)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value)


def _param(value) -> str:
    return value if isinstance(value, str) else json.dumps(list(value) if isinstance(value, tuple) else value)


def run_payload(group: list[dict]) -> dict:
    """The MLflow run of one softennet run, from its records (one per sweep naming it, as
    :func:`softennet.sweep.run_table.run_records` gives them): ``params``, ``metrics`` (name ->
    value), ``curves`` (name -> [(step, value)]), ``tags``, ``start``/``end`` (ms) and ``artifacts``."""
    first = group[0]
    run_dir = Path(first["run_dir"])
    metrics_file = read_json(run_dir / "metrics.json", "final test metrics") or {}
    config = {k: v for k, v in first.items() if k not in RUN_COLUMNS and k not in metrics_file}
    metrics = {k: n for k, v in metrics_file.items() if (n := _number(v)) is not None}
    curves: dict[str, list[tuple[int, float]]] = {}
    for line in read_history(run_dir):
        step = int(line.get("step") or 0)
        for key, value in line.items():
            n = _number(value)
            if key not in CURVE_SKIP and n is not None:
                curves.setdefault(f"{line.get('kind', 'log')}/{key}", []).append((step, n))
    names = [f"{r['sweep']}:{r['key']}" for r in group if r.get("sweep")]
    tags = {RUN_ID_TAG: first["id"], "sweep": ",".join(dict.fromkeys(r["sweep"] for r in group if r.get("sweep"))),
            "label": ",".join(dict.fromkeys(r["label"] for r in group if r.get("label"))),
            "seed": "" if first.get("seed") is None else str(first["seed"]),
            "code_digest": first.get("code_digest") or "", "stale": str(bool(first.get("stale"))).lower(),
            "state": first["state"], "commit": first.get("commit") or "",
            "mlflow.runName": names[0] if names else first["id"]}
    params = {k: _param(v) for k, v in config.items()}
    content = hashlib.sha256(json.dumps([params, metrics, curves], sort_keys=True, default=str).encode()).hexdigest()
    tags[CONTENT_TAG] = content[:16]
    status = read_json(run_dir / "status.json", "run status") or {}
    return {"params": params, "metrics": metrics, "curves": curves, "tags": tags,
            "start": _ms(status.get("started")), "end": _ms(status.get("finished")),
            "status": EXPORTED_STATES[first["state"]], "step": int(metrics_file.get("global_step") or 0),
            "artifacts": [run_dir / name for name in ARTIFACTS if (run_dir / name).is_file()]}


def _ms(stamp: Optional[str]) -> Optional[int]:
    if not stamp:
        return None
    try:
        return int(datetime.strptime(stamp, "%Y-%m-%dT%H:%M:%S%z").timestamp() * 1000)
    except ValueError:
        return None


def group_runs(records: Iterable[dict]) -> dict[str, list[dict]]:
    """Records by run id (a run several sweeps share is one MLflow run), in first-seen order."""
    groups: dict[str, list[dict]] = {}
    for r in records:
        groups.setdefault(r["id"], []).append(r)
    return groups


# ---------------------------------------------------------------------------------------------
# writing


def _chunks(items: list, size: int = BATCH):
    for i in range(0, len(items), size):
        yield items[i:i + size]


def _log(client, mlflow_id: str, payload: dict, with_numbers: bool) -> None:
    """Params, tags (always: they may change, e.g. ``stale``), metrics and curves (``with_numbers``:
    a new MLflow run only, their history cannot be rewritten), artifacts."""
    from mlflow.entities import Metric, Param, RunTag

    stamp = payload["end"] or payload["start"] or 0
    if with_numbers:
        points = [Metric(k, v, stamp, payload["step"]) for k, v in payload["metrics"].items()]
        points += [Metric(k, v, stamp, step) for k, series in payload["curves"].items() for step, v in series]
        for part in _chunks([Param(k, v) for k, v in payload["params"].items()]):
            client.log_batch(mlflow_id, params=part)
        for part in _chunks(points, 1000):
            client.log_batch(mlflow_id, metrics=part)
    for part in _chunks([RunTag(k, v) for k, v in payload["tags"].items()]):
        client.log_batch(mlflow_id, tags=part)
    for path in payload["artifacts"]:
        client.log_artifact(mlflow_id, str(path))
    client.set_terminated(mlflow_id, status=payload["status"], end_time=payload["end"])


def artifact_root(uri: str) -> Optional[str]:
    """Where a new experiment keeps its artifacts: beside the database for ``sqlite:///PATH``
    (``mlartifacts/`` next to it, instead of MLflow's ``./mlruns`` of the working folder); else
    MLflow's default (None: inside a file store, the server's choice for a server)."""
    if not uri.startswith("sqlite:///"):
        return None
    return (Path(uri[len("sqlite:///"):]).expanduser().resolve().parent / "mlartifacts").as_uri()


def _experiment_id(client, name: str, uri: str) -> str:
    found = client.get_experiment_by_name(name)
    if found is None:
        return client.create_experiment(name, artifact_location=artifact_root(uri))
    if found.lifecycle_stage != "active":
        client.restore_experiment(found.experiment_id)
    return found.experiment_id


def _existing(client, experiment_id: str) -> dict[str, list]:
    """softennet run id -> the active MLflow runs carrying it."""
    found: dict[str, list] = {}
    token = None
    while True:
        page = client.search_runs([experiment_id], filter_string=f"tags.`{RUN_ID_TAG}` != ''",
                                  max_results=1000, page_token=token)
        for run in page:
            found.setdefault(run.data.tags[RUN_ID_TAG], []).append(run)
        token = page.token
        if not token:
            return found


def export_runs(records: Iterable[dict], to: Union[str, os.PathLike], experiment: str = "softennet",
                log: Optional[Callable[[str], None]] = None) -> dict:
    """Export the finished and failed runs among ``records`` (see the module docstring) to the
    tracking store ``to``. Returns ``{"tracking_uri", "experiment_id", "created", "updated",
    "replaced", "skipped"}``: counts, ``skipped`` the runs neither done nor failed."""
    client_type = _import_mlflow()
    uri = tracking_uri(to)
    client = client_type(tracking_uri=uri)
    say = log or (lambda msg: None)
    experiment_id = _experiment_id(client, experiment, uri)
    existing = _existing(client, experiment_id)
    counts = {"created": 0, "updated": 0, "replaced": 0, "skipped": 0}
    groups = group_runs(records)
    for i, (rid, group) in enumerate(groups.items(), 1):
        if group[0]["state"] not in EXPORTED_STATES:
            counts["skipped"] += 1
            continue
        payload = run_payload(group)
        runs = existing.get(rid, [])
        keep = next((r for r in runs if r.data.tags.get(CONTENT_TAG) == payload["tags"][CONTENT_TAG]), None)
        for old in runs:
            if old is not keep:
                client.delete_run(old.info.run_id)  # retrained (or a duplicate): replaced below
        if keep is not None:
            _log(client, keep.info.run_id, payload, with_numbers=False)
            counts["updated"] += 1
            action = "updated"
        else:
            made = client.create_run(experiment_id, start_time=payload["start"],
                                     tags={RUN_ID_TAG: rid}, run_name=payload["tags"]["mlflow.runName"])
            _log(client, made.info.run_id, payload, with_numbers=True)
            action = "replaced" if runs else "created"
            counts[action] += 1
        say(f"[{i}/{len(groups)}] {payload['tags']['mlflow.runName']} ({rid}): {action}")
    return {"tracking_uri": uri, "experiment_id": experiment_id, **counts}


__all__ = ["export_runs", "run_payload", "group_runs", "tracking_uri", "RUN_ID_TAG", "CONTENT_TAG"]
