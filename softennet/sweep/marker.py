"""The driver's marker: proof, checked by each task before it touches anything, that the task sees
the same run store as the ``sweep run`` process that sent it.

A Ray task runs on whichever node has room; when that node does not mount the store at the same
path, a task would create the store afresh on its local disk and train into a folder the driver
never reads. So the driver writes ``<store>/.markers/<nonce>.json`` (a random nonce per ``sweep run``,
so concurrent runners on one store never disturb each other's) before it submits anything and
removes it when it ends; :func:`check_marker` fails at once, naming the node, the path and the
fix, when the marker is not there. A marker left by a killed driver is removed by the next driver
on the same host (its pid is gone), or by any driver once it is a week old.
"""
from __future__ import annotations

import os
import time
import uuid
from pathlib import Path
from typing import Optional, Union

from softennet.errors import DataError
from softennet.runfiles import atomic_write_json, read_json
from softennet.sweep.lease import hostname, pid_alive, pid_start_time

MARKER_DIR = ".markers"
LEFTOVER_S = 7 * 24 * 3600.0  # s: any driver removes a marker this old


def marker_path(store_root: Union[str, Path], nonce: str) -> Path:
    return Path(store_root) / MARKER_DIR / f"{nonce}.json"


def write_marker(store_root: Union[str, Path]) -> str:
    """Write a new marker into the store (created if missing); returns its nonce."""
    nonce = uuid.uuid4().hex
    folder = Path(store_root) / MARKER_DIR
    folder.mkdir(parents=True, exist_ok=True)
    now = time.time()
    for old in folder.glob("*.json"):
        _remove_if_left_over(old, now)
    atomic_write_json(marker_path(store_root, nonce), {"nonce": nonce, "host": hostname(), "pid": os.getpid(),
                                                       "pid_start": pid_start_time(os.getpid()), "created": now})
    return nonce


def _remove_if_left_over(path: Path, now: float) -> None:
    """Delete a marker whose driver is gone (same host, pid dead) or that is older than a week."""
    try:
        old = now - path.stat().st_mtime > LEFTOVER_S
        try:
            info = read_json(path, "sweep driver marker") or {}
            dead = info.get("host") == hostname() and not pid_alive(int(info.get("pid", -1)), info.get("pid_start"))
        except (DataError, ValueError, TypeError):  # unreadable: only its age can tell
            dead = False
        if old or dead:
            path.unlink()
    except OSError:  # removed meanwhile by another driver
        pass


def remove_marker(store_root: Union[str, Path], nonce: str) -> None:
    try:
        marker_path(store_root, nonce).unlink()
    except FileNotFoundError:
        pass


def check_marker(store_root: Union[str, Path], nonce: str) -> Optional[str]:
    """None when this process sees the driver's marker ``nonce`` in ``store_root``; else the error
    (naming this node, the path and the fix). Reads only: creates nothing."""
    path = marker_path(store_root, nonce)
    try:
        data = read_json(path, "sweep driver marker")
    except Exception as exc:  # an unreadable marker is as bad as a missing one
        data, why = None, f"unreadable ({exc})"
    else:
        why = "missing" if data is None else "holds another nonce"
    if data is not None and data.get("nonce") == nonce:
        return None
    return (f"node {hostname()}: the run store {store_root} is not the one the sweep driver writes to "
            f"(its marker {path} is {why} here), so this task would train into a folder nobody reads; "
            "fix: put the store on a filesystem every node mounts at the same path (NFS, Lustre, ...) and "
            "pass --store with that path (the phantom cache, $SOFTENNET_CACHE, likewise)")
