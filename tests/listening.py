"""Which processes of a job listen where: /proc's TCP tables and each process's fds, named as
the "Ray and security" table of docs/security.md names them (tests/engine/test_ray_security.py,
tests/vllm_cpu)."""

from __future__ import annotations

import ipaddress
import os
import re
import subprocess
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _descendants(root: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            children.setdefault(ppid, []).append(int(entry))
    out, todo = set(), [root]
    while todo:
        pid = todo.pop()
        out.add(pid)
        todo.extend(children.get(pid, []))
    return out


def _listening_inodes() -> dict[str, ipaddress._BaseAddress]:
    """inode -> bound address of every listening TCP socket (/proc/net/tcp and tcp6)."""
    out = {}
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] != "0A":  # TCP_LISTEN
                continue
            raw = bytes.fromhex(fields[1].split(":")[0])
            # The kernel prints the address as host-order 32-bit words.
            packed = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
            out[fields[9]] = ipaddress.ip_address(packed)
    return out


def _is_loopback(address) -> bool:
    mapped = getattr(address, "ipv4_mapped", None)
    return address.is_loopback or bool(mapped and mapped.is_loopback)


def component(comm: str, is_driver: bool, cmdline: str = "") -> str:
    """The docs/security.md table's name for the process that owns a socket."""
    if is_driver:
        return "driver"
    if comm in ("gcs_server", "raylet"):
        return comm
    if comm.startswith("ray::RuntimeEnv"):
        return "runtime-env agent"
    if comm.startswith("ray::"):
        return "worker"
    # Ray's Python daemons, started where Ray's optional web packages (aiohttp) are installed
    for script, name in (
        ("ray/dashboard/dashboard.py", "dashboard"),
        ("ray/autoscaler/_private/monitor.py", "monitor"),
    ):
        if script in cmdline:
            return name
    return comm


def _sockets_of(pids: set[int], driver: int) -> set[tuple[str, str, bool]]:
    """(component, address, loopback) of each listening socket the processes hold."""
    inodes = _listening_inodes()
    out = set()
    for pid in pids:
        try:
            comm = Path(f"/proc/{pid}/comm").read_text().strip()
            cmdline = Path(f"/proc/{pid}/cmdline").read_text().replace("\0", " ")
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            match = re.fullmatch(r"socket:\[(\d+)\]", link)
            if match and match.group(1) in inodes:
                address = inodes[match.group(1)]
                out.add((component(comm, pid == driver, cmdline), str(address), _is_loopback(address)))
    return out


def readme_components() -> dict[str, str]:
    """component -> where it listens, from the "Ray and security" table of docs/security.md."""
    text = (ROOT / "docs" / "security.md").read_text()
    section = text.split("## Ray and security", 1)[1].split("\n## ", 1)[0]
    rows = re.findall(r"^\| `([^`]+)` \| [^|]+ \| ([^|]+) \|$", section, flags=re.M)
    return {name: where.strip() for name, where in rows}


def watch_job(cmd, env, cwd=ROOT, timeout: float | None = None) -> tuple[int, str, set[tuple[str, str, bool]]]:
    """Run ``cmd`` and sample the listening sockets of its process tree until it exits:
    ``(returncode, output, {(component, address, loopback)})``. The output goes to a file while
    it runs (a pipe read only at the end would fill and stall a talkative job)."""
    with tempfile.TemporaryFile("w+") as output:
        job = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=output, stderr=subprocess.STDOUT, text=True)
        seen: set = set()
        start = time.monotonic()
        while job.poll() is None:
            if timeout is not None and time.monotonic() - start > timeout:
                job.kill()
                job.wait()
                break
            seen |= _sockets_of(_descendants(job.pid), job.pid)
            time.sleep(0.2)
        output.seek(0)
        return job.returncode, output.read(), seen


def assert_loopback_or_documented(seen) -> None:
    """Every listening component is in the docs/security.md table, and those it puts on 127.0.0.1
    stay there."""
    documented = readme_components()
    names = {name for name, _, _ in seen}
    assert {"gcs_server", "raylet", "worker"} <= names, f"Ray's servers were not observed: {seen}"
    undocumented = names - set(documented)
    assert not undocumented, f"listening components missing from the docs/security.md table: {undocumented}"
    exposed = {(name, address) for name, address, loopback in seen if not loopback and documented[name] == "127.0.0.1"}
    assert not exposed, f"listening beyond loopback, docs/security.md says loopback: {exposed}"
