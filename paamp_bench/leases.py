"""Leases: how several run-alls (or hosts) on one results location share the work.

A runner claims a (cell, repeat) by creating `<record name>.lease` in the location's
`leases/` folder with O_CREAT | O_EXCL (exactly one creator wins, also on a shared file
system). The lease holds its owner (host, pid, a random token) and an expiry; the owner
renews it while the cell runs and deletes it after the record is written. A lease is
stale when it has expired, or at once when its owner is a dead process on this host (a
SIGKILLed runner); a stale lease is broken by renaming it to a unique name (one breaker
wins) and the cell is claimed anew. Nothing here touches a number: records do that.
"""

from __future__ import annotations

import json
import os
import socket
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from .fsutil import atomic_write

DEFAULT_TTL_S = 120.0  # a lease unrenewed for this long belongs to a runner that is gone


@dataclass
class Lease:
    path: Path
    token: str
    ttl: float

    def renew(self) -> bool:
        """Push the expiry on; False if the lease was broken meanwhile (then the cell is someone else's)."""
        if _read(self.path).get("token") != self.token:
            return False
        atomic_write(self.path, _content(self.token, self.ttl))
        return True

    def release(self) -> None:
        if _read(self.path).get("token") == self.token:
            self.path.unlink(missing_ok=True)


def _content(token: str, ttl: float) -> str:
    return json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "token": token,
                       "expires": time.time() + ttl})


def _read(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def is_stale(info: dict, now: float | None = None) -> bool:
    now = time.time() if now is None else now
    if not info:
        return True  # unreadable or half-written by a runner killed at creation: nobody owns it
    if float(info.get("expires", 0)) < now:
        return True
    return info.get("host") == socket.gethostname() and not _pid_alive(int(info.get("pid", -1)))


def claim(folder: Path, name: str, ttl: float = DEFAULT_TTL_S) -> Lease | None:
    """The lease on `name`, or None while another live runner holds it."""
    folder.mkdir(exist_ok=True)
    path = folder / f"{name}.lease"
    token = uuid.uuid4().hex
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            info = _read(path)
            if not info:
                # being written right now, or left empty by a killed creator: judge it by its age
                try:
                    if time.time() - path.stat().st_mtime < 5.0:
                        return None
                except FileNotFoundError:
                    continue
            elif not is_stale(info):
                return None
            _break(folder, path, name, info.get("token"), token)
            continue
        with os.fdopen(fd, "w") as f:
            f.write(_content(token, ttl))
        return Lease(path, token, ttl)
    return None


def _break(folder: Path, path: Path, name: str, stale_token, my_token: str) -> None:
    """Move a stale lease away; if what was moved turns out to be a fresh lease (a racing breaker
    re-claimed in between), put it back. Records are named by their key, so even a lost race can
    only run a cell twice, never store it twice."""
    aside = folder / f".{name}.broken-{my_token}"
    try:
        os.rename(path, aside)
    except FileNotFoundError:
        return
    if _read(aside).get("token") != stale_token and not is_stale(_read(aside)):
        try:
            os.link(aside, path)
        except FileExistsError:
            pass
    aside.unlink(missing_ok=True)

