"""Per-run leases: at most one process trains a run at a time, across processes and hosts.

A lease is the file ``<run_dir>/lease.json`` holding ``{pid, host, pid_start, token, heartbeat,
acquired}``. It is created atomically and exclusively: the content is written to a private temp
file which is then ``os.link``-ed to ``lease.json``; ``link`` fails when the name exists, so exactly
one claimant wins and nobody ever sees a half-written lease (this also holds on NFS, where
``O_EXCL`` historically did not).

A lease is *stale* when its holder is gone: on the same host, the pid no longer exists (or was
reused by a process with another start time); on another host, its heartbeat is older than
``timeout`` seconds. A stale lease is broken under a short-lived break lock (``lease.json.break``,
also created exclusively): the breaker re-reads the lease, checks it is still the same stale token,
and removes it; then it claims normally. So two processes that both see a stale lease never both
take it over.

The holder refreshes its heartbeat (the file's mtime) from a daemon thread (``start_heartbeat``);
each refresh first checks the token is still its own, and marks the lease ``lost`` otherwise (another host decided this
holder was dead), so the holder can stop instead of training alongside the new owner.
"""
from __future__ import annotations

import json
import os
import socket
import threading
import time
import uuid
from pathlib import Path
from typing import Optional

from softennet.runfiles import read_json

LEASE_NAME = "lease.json"
DEFAULT_TIMEOUT_S = 120.0  # heartbeat age after which another host's lease counts as stale
HEARTBEAT_S = 10.0
BREAK_LOCK_TIMEOUT_S = 30.0  # a break lock is held for milliseconds; older ones are leftovers


def hostname() -> str:
    return socket.gethostname()


def pid_start_time(pid: int) -> Optional[str]:
    """Start time of ``pid`` in clock ticks since boot (Linux ``/proc``), or None where unknown."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            text = fh.read()
    except OSError:
        return None
    fields = text.rsplit(")", 1)[-1].split()
    return fields[19] if len(fields) > 19 else None


def pid_alive(pid: int, start: Optional[str] = None) -> bool:
    """Whether process ``pid`` exists on this host (and, if ``start`` is given, is the same process)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    if start is not None:
        now = pid_start_time(pid)
        if now is not None and now != start:
            return False  # the pid was reused
    return True


def read_lease(run_dir: Path) -> Optional[dict]:
    """The lease of ``run_dir`` as a dict, or None when there is none. A lease is written in full
    before it is linked into place, so a corrupt one raises :class:`~softennet.runfiles.CorruptFileError`.
    ``heartbeat`` is the later of the recorded time and the file's mtime (what heartbeats touch)."""
    path = Path(run_dir) / LEASE_NAME
    info = read_json(path, "run lease")
    if info is None:
        return None
    try:
        mtime = path.stat().st_mtime
    except FileNotFoundError:  # released between the two reads
        return None
    info["heartbeat"] = max(float(info.get("heartbeat", 0.0)), mtime)
    return info


def is_stale(info: dict, timeout: float = DEFAULT_TIMEOUT_S, now: Optional[float] = None) -> bool:
    """Whether the holder of lease ``info`` is gone (see the module docstring)."""
    now = time.time() if now is None else now
    if info.get("host") == hostname():
        return not pid_alive(int(info.get("pid", -1)), info.get("pid_start"))
    return now - float(info.get("heartbeat", 0.0)) > timeout


def _write_private(path: Path, data: dict) -> Path:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    with open(tmp, "w") as fh:
        json.dump(data, fh)
        fh.flush()
        os.fsync(fh.fileno())
    return tmp


def _break_stale(path: Path, stale: dict) -> bool:
    """Remove the stale lease ``stale`` at ``path`` if it is still that one; True if removed."""
    brk = path.with_name(path.name + ".break")
    try:
        fd = os.open(brk, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        try:
            if time.time() - brk.stat().st_mtime > BREAK_LOCK_TIMEOUT_S:
                brk.unlink()  # left by a breaker that died mid-break
        except OSError:
            pass
        return False
    os.close(fd)
    try:
        current = read_json(path, "run lease")
        if current is None:
            return True  # already gone
        if current.get("token") != stale.get("token"):
            return False  # someone else took it over meanwhile
        path.unlink()
        return True
    finally:
        try:
            brk.unlink()
        except OSError:
            pass


class Lease:
    """A held lease on one run directory. Use :meth:`claim` to get one."""

    def __init__(self, run_dir: Path, info: dict, previous: Optional[dict]):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LEASE_NAME
        self.info = info
        self.previous = previous  # the stale lease this one took over, if any
        self.lost = False
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None

    @property
    def token(self) -> str:
        return self.info["token"]

    @classmethod
    def claim(cls, run_dir: Path, timeout: float = DEFAULT_TIMEOUT_S, pid: Optional[int] = None) -> Optional["Lease"]:
        """Take the lease of ``run_dir`` if it is free or stale; None when a live holder has it."""
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        path = run_dir / LEASE_NAME
        pid = os.getpid() if pid is None else pid
        previous = None
        for _ in range(5):
            now = time.time()
            info = {"pid": pid, "host": hostname(), "pid_start": pid_start_time(pid),
                    "token": uuid.uuid4().hex, "heartbeat": now, "acquired": now}
            tmp = _write_private(path, info)
            try:
                os.link(tmp, path)
                return cls(run_dir, info, previous)
            except FileExistsError:
                pass
            finally:
                tmp.unlink()
            current = read_lease(run_dir)
            if current is None:
                # just released, or unreadable for a moment: look again shortly
                time.sleep(0.05)
                continue
            if not is_stale(current, timeout):
                return None
            if _break_stale(path, current):
                previous = current
            else:
                time.sleep(0.05)
        return None

    def heartbeat(self) -> bool:
        """Refresh the heartbeat; False (and ``lost``) when the lease is no longer ours.

        A heartbeat only touches the file's mtime and never rewrites its content, so even when a
        new owner replaces the lease between our check and our touch, ownership stays theirs (the
        touch merely makes their lease look fresh, which it is)."""
        current = read_lease(self.run_dir)
        if current is None or current.get("token") != self.token:
            self.lost = True
            return False
        now = time.time()
        os.utime(self.path, (now, now))
        self.info = {**self.info, "heartbeat": now}
        return True

    def start_heartbeat(self, interval: float = HEARTBEAT_S) -> None:
        def beat() -> None:
            while not self._stop.wait(interval):
                try:
                    if not self.heartbeat():
                        return
                except OSError:
                    pass  # a transient filesystem error: try again next beat

        self._thread = threading.Thread(target=beat, name=f"lease-{self.run_dir.name}", daemon=True)
        self._thread.start()

    def release(self) -> None:
        """Stop the heartbeat and remove the lease file if it is still ours."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        current = read_lease(self.run_dir)
        if current is not None and current.get("token") == self.token:
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass

    def __enter__(self) -> "Lease":
        return self

    def __exit__(self, *exc) -> None:
        self.release()
