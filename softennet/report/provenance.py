"""Where a report's numbers come from: sweeps (spec hashes), runs (ids, commits, devices), the
data set (the phantom with its seed and parameters, or UCL 2019...), the preset, the date.

Plain dicts, so that every renderer prints the same record and the JSON carries it whole.
"""
from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import Any, Optional

import yaml

from softennet.paths import portable_path
from softennet.registry import CAMERAS, DATASETS
from softennet.version import __version__


def describe_data(data: Any) -> tuple[str, str]:
    """(short, long) description of a ``DataConfig`` (or its dict). Phantom results are always
    labelled phantom, never UCL 2019."""
    d = data.model_dump(mode="json") if hasattr(data, "model_dump") else dict(data)
    kind = d.get("dataset", "?")
    entry = DATASETS.get(kind) if kind in DATASETS else None
    short = entry.fact("title") if entry is not None else str(kind)
    size = f"{d.get('height')}x{d.get('width')} px input"
    if entry is None:
        return short, f"{kind} data; {size}"
    long = entry.fact("description")
    if entry.fact("renders"):  # the rendered phantom: its seed and parameters are the data
        p = d.get("phantom") or {}
        camera = p.get("camera", "pinhole")
        cam = f"{camera} camera, {p.get('fov_deg', 90):g} deg FOV"
        if camera in CAMERAS and CAMERAS.get(camera).fact("params"):
            cam += f", xi {p.get('xi')}, alpha {p.get('ds_alpha')}"
        long += (f": seed {p.get('seed')}, {p.get('sequences')} sequences x {p.get('frames')} frames, "
                 f"{p.get('size')} px, {cam}")
    return short, f"{long}; {size}"


def spec_base(path: Path) -> Optional[str]:
    """The ``base:`` of a sweep file when it names a preset or file (the preset of its runs)."""
    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, yaml.YAMLError):
        return None
    base = data.get("base") if isinstance(data, dict) else None
    if isinstance(base, dict):
        return f"inline (extends {base['extends']})" if "extends" in base else "inline"
    return None if base is None else str(base)


def collect(sweeps: list[dict], runs: list[dict], git: dict, now: Optional[_dt.datetime] = None) -> dict:
    """Assemble the provenance record.

    ``sweeps``: dicts with name, path, spec_hash, preset, store, data (long description);
    ``runs``: dicts with id, sweep, label, seed, state and, from ``env.json``, commit, dirty, device, host,
    precision (the resolved training precision, fp32 | bf16 | fp16; None for runs that predate it),
    compiled (whether the training step ran through torch.compile; None for runs that predate it).
    The sweeps' ``path`` and ``store`` are recorded by :func:`softennet.paths.portable_path`
    (relative to the working folder where they lie inside it), since reports are committed.
    """
    now = now or _dt.datetime.now(_dt.timezone.utc)
    sweeps = [{**s, "path": portable_path(s["path"]), "store": portable_path(s["store"])} for s in sweeps]
    devices = sorted({r["device"] for r in runs if r.get("device")})
    precisions = sorted({r["precision"] for r in runs if r.get("precision")})
    steps = sorted({"compiled" if r["compiled"] else "eager" for r in runs if r.get("compiled") is not None})
    commits = sorted({r["commit"] for r in runs if r.get("commit")})
    return {
        "generated": now.isoformat(timespec="seconds"),
        "softennet_version": __version__,
        "git": git,
        "sweeps": sweeps,
        "datasets": sorted({s["data"] for s in sweeps}),
        "presets": sorted({s["preset"] for s in sweeps if s.get("preset")}),
        "devices": devices,
        "precisions": precisions,
        "training_steps": steps,
        "run_commits": commits,
        "runs": runs,
        "reference": "SoftEnNet paper (Mathew et al. 2023), Tables I-III, UCL 2019 synthetic test split; "
                     "quoted from softennet/reference/paper_tables.yaml",
    }


def rejudged_entry(prov: dict, method: str, from_method: str, sweeps: list[dict], git: dict,
                   now: Optional[_dt.datetime] = None) -> dict:
    """The ``rejudged`` record of a report whose statistics were recomputed by ``method`` from the
    values its ``report.json`` recorded (:mod:`softennet.report.rejudge`): when, at which commit,
    from the report generated when (``prov``, the report's provenance) and by which method, with
    the sweeps (name, path, spec hash) whose claims were judged."""
    now = now or _dt.datetime.now(_dt.timezone.utc)
    return {"date": now.isoformat(timespec="seconds"), "git": git, "method": method,
            "from_generated": prov.get("generated"), "from_method": from_method,
            "sweeps": [{**s, "path": portable_path(s["path"])} for s in sweeps]}


def rejudged_sentence(prov: dict) -> Optional[str]:
    """How a re-judged report says so (``None`` for a report built from its runs)."""
    entry = prov.get("rejudged")
    if not entry:
        return None
    git = entry.get("git") or {}
    commit = (git.get("commit") or "unknown")[:12] + (" (dirty)" if git.get("dirty") else "")
    return (f"re-judged on {entry['date']} at commit {commit} under the {entry['method']} method from the values recorded in "
            f"the report generated at {entry.get('from_generated') or 'an unknown time'} (judged then by "
            f"{entry.get('from_method') or 'an unknown method'}); the runs were not re-read")


def summary_lines(prov: dict) -> list[tuple[str, str]]:
    """(field, value) pairs for the provenance block of the Markdown and HTML pages."""
    git = prov.get("git") or {}
    commit = git.get("commit") or "unknown"
    if git.get("dirty"):
        commit += " (uncommitted changes)"
    n_done = sum(r.get("state") == "done" for r in prov["runs"])
    return [
        ("Generated", prov["generated"]),
        ("Code", f"softennet {prov['softennet_version']}, git {commit}"),
        ("Sweeps", "; ".join(f"{s['name']} ({s['path']}, spec {s['spec_hash']})" for s in prov["sweeps"])),
        ("Data (our runs)", "; ".join(prov["datasets"])),
        ("Preset", ", ".join(prov["presets"]) or "-"),
        ("Device", ", ".join(prov["devices"]) or "-"),
        ("Training precision", ", ".join(prov.get("precisions") or []) or "-"),
        ("Training step", ", ".join(prov.get("training_steps") or []) or "eager (not recorded)"),
        ("Runs", f"{len(prov['runs'])} ({n_done} done); trained at commit "
                 + (", ".join(c[:12] for c in prov["run_commits"]) or "-")),
        ("Paper numbers", prov["reference"]),
    ] + ([("Re-judged", rejudged_sentence(prov))] if prov.get("rejudged") else [])
