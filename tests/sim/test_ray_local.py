"""A local Ray started by ``--backend ray`` without an address listens on loopback only and dies with the
process that started it, kill -9 included (issue 24, item 5). The driver runs in a subprocess (its own
Ray); the sockets are read from /proc/net/tcp{,6} and matched to the driver's process tree by inode."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("ray", reason="the Ray backend's extra is not installed (pip install '.[distributed]')")
if not Path("/proc/net/tcp").is_file():
    pytest.skip("no /proc/net/tcp (not Linux): the listening sockets cannot be read", allow_module_level=True)
pytestmark = pytest.mark.ray

ROOT = Path(__file__).resolve().parents[2]
DRIVER = """
import os, sys, time
from attnimp_sumo.sim.runner.ray_backend import RayExecutor
ex = RayExecutor(1, "", 120.0)
print(ex.submit(os.getpid).result(timeout=300), flush=True)
print("ready", flush=True)
time.sleep(900)
"""


def _start_time(pid: int) -> str | None:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except OSError:
        return None


def _tree(root: int) -> set[int]:
    kids: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            with contextlib.suppress(OSError):
                kids.setdefault(int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1]), []).append(int(d))
    out, todo = set(), [root]
    while todo:
        p = todo.pop()
        if p not in out:
            out.add(p)
            todo += kids.get(p, [])
    return out


def _addr(hexaddr: str) -> str:
    """/proc/net/tcp{,6}'s local address as text: 0100007F:1F90 -> 127.0.0.1."""
    h = hexaddr.split(":")[0]
    raw = bytes.fromhex(h)
    if len(raw) == 4:
        return ".".join(str(b) for b in raw[::-1])
    words = [raw[i:i + 4][::-1] for i in range(0, 16, 4)]
    b = b"".join(words)
    if b[:12] == b"\0" * 10 + b"\xff\xff":
        return "::ffff:" + ".".join(str(x) for x in b[12:])
    return ":".join(b[i:i + 2].hex() for i in range(0, 16, 2))


def _listening(pids: set[int]) -> list[tuple[int, str, str]]:
    """(pid, command name, local address) of every listening TCP socket held by ``pids``."""
    inodes = {}
    for f in ("/proc/net/tcp", "/proc/net/tcp6"):
        if Path(f).is_file():
            for ln in Path(f).read_text().splitlines()[1:]:
                parts = ln.split()
                if parts[3] == "0A":  # LISTEN
                    inodes[parts[9]] = _addr(parts[1])
    out = []
    for p in pids:
        try:
            fds = os.listdir(f"/proc/{p}/fd")
            name = Path(f"/proc/{p}/comm").read_text().strip()
        except OSError:
            continue
        for fd in fds:
            try:
                t = os.readlink(f"/proc/{p}/fd/{fd}")
            except OSError:
                continue
            if t.startswith("socket:[") and t[8:-1] in inodes:
                out.append((p, name, inodes[t[8:-1]]))
    return out


def _loopback(a: str) -> bool:
    return a.startswith("127.") or a.startswith("::ffff:127.") or a == "0000:0000:0000:0000:0000:0000:0000:0001"


def test_a_local_ray_listens_on_loopback_only_and_dies_with_a_killed_parent(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("RAY_ADDRESS", None)
    drv = subprocess.Popen([sys.executable, "-c", DRIVER], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                           text=True, env=env, cwd=tmp_path)
    try:
        actor = int(drv.stdout.readline())
        assert drv.stdout.readline().strip() == "ready"
        pids = _tree(drv.pid) - {drv.pid}
        assert actor in pids
        socks = _listening(pids | {drv.pid})
        assert len(socks) >= 3, socks  # GCS, raylet, workers: the test sees Ray's servers
        assert [s for s in socks if not _loopback(s[2])] == [], socks
        started = {p: _start_time(p) for p in pids}
    finally:
        os.kill(drv.pid, signal.SIGKILL)
        drv.wait()
    alive = dict(started)
    for _ in range(120):  # Ray's own agents would linger about a minute; the watchdog kills them at once
        alive = {p: st for p, st in alive.items() if _start_time(p) == st}
        if not alive:
            break
        time.sleep(0.25)
    names = {}
    for p in alive:
        with contextlib.suppress(OSError):
            names[p] = Path(f"/proc/{p}/comm").read_text().strip()
    for p in alive:  # do not leave them behind when the test fails
        with contextlib.suppress(OSError):
            os.kill(p, signal.SIGKILL)
    assert not names, f"outlived the killed driver: {names}"
