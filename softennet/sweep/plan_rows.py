"""The rows of ``sweep plan`` / ``sweep status`` and of ``softennet.api.plan``: one per distinct run
id of the loaded sweeps, with every sweep:label pointing to it, its state, dependency and staleness."""
from __future__ import annotations

from softennet.sweep.deps import dependency_id, describe
from softennet.sweep.stale import StaleChecker


def _row(v, store, checker, with_metrics: bool, names: dict) -> dict:
    st = store.status(v.id)
    stale = checker.check(store.run_dir(v.id), v.config.data) if st["state"] == "done" else None
    row = {"id": v.id, "label": v.label, "display": v.display, "paper_row": v.paper_row, "seed": v.seed,
           "sweeps": [], "labels": [], "overrides": v.overrides, "state": st["state"],
           "stale": stale is not None, "staleness": stale.to_json() if stale else None,
           "attempts": st.get("attempts", 0), "run_dir": st["run_dir"],
           "depends_on": dependency_id(v), "dependency": describe(v, names)}
    if with_metrics:
        row["metrics"] = store.metrics(v.id)
        row["error"] = st.get("error")
        lease = st.get("lease")
        row["lease"] = {k: lease.get(k) for k in ("pid", "host", "heartbeat")} if lease else None
        row["progress"] = store.progress(v.id) if st["state"] == "running" else None
    return row


def plan_rows(specs, store, with_metrics: bool = False) -> list[dict]:
    """One row per distinct run id, with every sweep:label that points to it, its dependency and
    its staleness."""
    checker = StaleChecker()
    names = {v.id: v.label for spec in specs for v in spec.variants}
    rows: dict[str, dict] = {}
    for spec in specs:
        for v in spec.variants:
            if v.id not in rows:
                rows[v.id] = _row(v, store, checker, with_metrics, names)
            rows[v.id]["sweeps"].append(spec.name)
            rows[v.id]["labels"].append(f"{spec.name}:{v.key}")
    return list(rows.values())


__all__ = ["plan_rows"]
