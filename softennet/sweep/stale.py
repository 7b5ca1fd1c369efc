"""Stale runs: finished runs whose recorded code or data differs from what a run would use now.

A run stays ``done`` when it is stale (its metrics exist and can be read); staleness is a separate
flag because it depends on more than the run's files: on the code of this process and on the data
the variant points at now (``data.root`` is not part of the id). :class:`StaleChecker` computes the
current code digest once and each distinct data source's fingerprint once, then compares them with
each run's ``fingerprint.json`` (:mod:`softennet.fingerprint`). A run without that file was trained
before fingerprints were recorded: nothing vouches for it, so it is stale too.

A data source that cannot be read now (a folder on another machine, an unset ``$SOFTENNET_UCL2019``)
is not held against a run: its data is reported unchecked, not stale. No torch here.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional, Union

from softennet.config import ConfigError, DataConfig
from softennet.errors import DataError
from softennet.fingerprint import code_digest, data_fingerprint, read_run_fingerprint
from softennet.runfiles import read_json


@dataclass(frozen=True)
class Staleness:
    """Why a finished run is stale. ``code`` / ``data``: that digest differs from the current one
    (or was never recorded); ``commit``: the git commit the run was trained at (None if unknown)."""

    code: bool
    data: bool
    commit: Optional[str]
    reason: str

    @property
    def short(self) -> str:
        """A few words for a table footnote: what changed, since which commit."""
        since = f" since commit {self.commit[:8]}" if self.commit else ""
        if self.reason.startswith("no fingerprint"):
            return "no code digest recorded" + (f" (trained at commit {self.commit[:8]})" if self.commit else "")
        what = " and ".join(k for k in ("code", "data") if getattr(self, k))
        return f"{what} changed{since}"

    def to_json(self) -> dict:
        return asdict(self)


def _source_key(data_cfg) -> str:
    keys = ("dataset", "root", "cache_dir", "frame_range")
    d = data_cfg.model_dump(mode="json")
    blob = {k: d.get(k) for k in keys}
    if data_cfg.root is None:
        blob["phantom"] = d.get("phantom")
    return json.dumps(blob, sort_keys=True)


def _data_config(data):
    """A ``DataConfig`` from itself or its dict; None when absent or no longer valid (a run's
    ``config.yaml`` written by older code: its data is then not compared)."""
    if data is None or not isinstance(data, dict):
        return data

    try:
        return DataConfig.model_validate(data)
    except (ValueError, ConfigError):
        return None


def _trained_commit(run_dir: Path, recorded: Optional[dict]) -> Optional[str]:
    commit = ((recorded or {}).get("code") or {}).get("commit")
    if commit is None:
        env = read_json(run_dir / "env.json", "run environment record") or {}
        commit = (env.get("git") or {}).get("commit")
    return commit


class StaleChecker:
    """Compares finished runs with the current code (under ``code_root``, default: this package)
    and the current data; :meth:`check` returns a :class:`Staleness` or None (up to date)."""

    def __init__(self, code_root: Union[str, Path, None] = None):
        self.code_root = code_root
        self._code: Optional[str] = None
        self._data: dict[str, Optional[str]] = {}

    @property
    def current_code(self) -> str:
        if self._code is None:
            self._code = code_digest(self.code_root)
        return self._code

    def current_data(self, data_cfg) -> Optional[str]:
        """The digest of the data ``data_cfg`` points at now, or None when it cannot be read."""
        key = _source_key(data_cfg)
        if key not in self._data:
            try:
                self._data[key] = data_fingerprint(data_cfg)["digest"]
            except (DataError, OSError):
                self._data[key] = None
        return self._data[key]

    def check(self, run_dir: Union[str, Path], data_cfg) -> Optional[Staleness]:
        """Staleness of the finished run in ``run_dir`` whose variant reads ``data_cfg`` now (a
        ``DataConfig``, its dict as in ``config.yaml``, or None to compare the code only)."""
        run_dir = Path(run_dir)
        data_cfg = _data_config(data_cfg)
        recorded = read_run_fingerprint(run_dir)
        commit = _trained_commit(run_dir, recorded)
        at = f" (trained at commit {commit[:12]})" if commit else ""
        if recorded is None:
            return Staleness(True, True, commit, f"no fingerprint.json: trained before code digests were recorded{at}")
        attempts = [recorded, *recorded.get("resumed", [])]
        code_then = [(a.get("code") or {}).get("digest") for a in attempts]
        data_then = [(a.get("data") or {}).get("digest") for a in attempts]
        data_now = self.current_data(data_cfg) if data_cfg is not None else None
        code = any(c != self.current_code for c in code_then)
        data = data_now is not None and any(d != data_now for d in data_then)
        if not (code or data):
            return None
        parts = []
        if code:
            parts.append(f"code changed: digest {'/'.join(dict.fromkeys(map(str, code_then)))}, now {self.current_code}")
        if data:
            parts.append(f"data changed: fingerprint {'/'.join(dict.fromkeys(map(str, data_then)))}, now {data_now}")
        return Staleness(code, data, commit, "; ".join(parts) + at)


__all__ = ["Staleness", "StaleChecker"]
