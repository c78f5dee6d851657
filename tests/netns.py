"""Linux network namespaces joined by a veth link, so tests can run services as separate "hosts".

    with NetnsPair() as net:                    # skips the test where `ip netns add` is not permitted
        router = net.popen("a", [python, "-m", "saavn_common.bus.router", "--listen", f"tcp/{net.addr_a}:7447"])
        worker = net.popen("b", [python, ..., "--connect", f"tcp/{net.addr_a}:7447"])

Namespace "a" holds 10.231.0.1/24 and "b" 10.231.0.2/24 on the two ends of one veth pair, each with its own
loopback; nothing else is routed, so the only way between them is the link. Names carry the pid and a random
suffix, and the veth ends are created directly inside their namespaces, so parallel tests never collide.

    with NetnsStar(2) as net:                   # a hub namespace and N leaf "hosts", one veth link each
        net.popen("hub", [...router..., "--listen", "tcp/0.0.0.0:7447"])
        net.popen("leaf1", [...worker..., "--connect", f"tcp/{net.hub_addr(1)}:7447"])

Leaf i reaches the hub over its own link 10.231.i.0/24 (hub end 10.231.i.1 on `veth<i>`, leaf end 10.231.i.2 on
`veth0`); leaves have no route to each other, so everything between two leaves goes through the hub's processes.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import time
from typing import Sequence

import pytest

SUBNET = "10.231.0"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=check)


class _Namespaces:
    """What both topologies share: run a command inside one of ``self.names``' namespaces."""

    names: dict[str, str]
    _created: list[str]

    def _add_namespaces(self) -> None:
        """Create every namespace in ``names`` (recorded for close); skip the test where that is not permitted."""
        if shutil.which("ip") is None:
            pytest.skip("network namespace test needs iproute2 (`ip`), not installed here")
        for ns in self.names.values():
            res = _ip("netns", "add", ns, check=False)
            if res.returncode != 0:
                pytest.skip(f"`ip netns add` not permitted here: {res.stderr.strip()}")
            self._created.append(ns)

    def command(self, where: str, cmd: Sequence[str]) -> list[str]:
        return ["ip", "netns", "exec", self.names[where], *cmd]

    def popen(self, where: str, cmd: Sequence[str], **kw) -> subprocess.Popen:
        """``ip netns exec`` execs the command, so the Popen's pid is the service's own pid."""
        kw.setdefault("stdout", subprocess.PIPE)
        kw.setdefault("stderr", subprocess.STDOUT)
        kw.setdefault("text", True)
        return subprocess.Popen(self.command(where, cmd), **kw)

    def run(self, where: str, cmd: Sequence[str], **kw) -> subprocess.CompletedProcess:
        kw.setdefault("capture_output", True)
        kw.setdefault("text", True)
        kw.setdefault("timeout", 60)
        return subprocess.run(self.command(where, cmd), **kw)


class NetnsPair(_Namespaces):
    def __init__(self, delay_ms: float | None = None) -> None:
        tag = f"{os.getpid()}{secrets.token_hex(3)}"
        self.names = {"a": f"saavn-{tag}-a", "b": f"saavn-{tag}-b"}
        self.addr_a, self.addr_b = f"{SUBNET}.1", f"{SUBNET}.2"
        self.delay_ms = delay_ms
        self._created: list[str] = []

    def __enter__(self) -> "NetnsPair":
        try:
            self._add_namespaces()
            a, b = self.names["a"], self.names["b"]
            _ip("link", "add", "name", "veth0", "netns", a, "type", "veth", "peer", "name", "veth0", "netns", b)
            for ns, addr in ((a, self.addr_a), (b, self.addr_b)):
                _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", "veth0")
                _ip("-n", ns, "link", "set", "veth0", "up")
                _ip("-n", ns, "link", "set", "lo", "up")
                if self.delay_ms:  # emulate a wide-area link: the delay applies per direction
                    subprocess.run(["ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", "veth0", "root",
                                    "netem", "delay", f"{self.delay_ms}ms"], check=True, capture_output=True)
        except BaseException:
            self.close()
            raise
        return self

    def rx_bytes(self, side: str) -> int:
        """Bytes received on this side's end of the veth (proof that traffic crossed the link)."""
        info = json.loads(_ip("-n", self.names[side], "-j", "-s", "link", "show", "veth0").stdout)
        return int(info[0]["stats64"]["rx"]["bytes"])

    def close(self) -> None:
        # deleting a namespace destroys its veth end (and with it the peer); processes in it must be gone first
        for ns in self._created:
            _ip("netns", "del", ns, check=False)
        self._created.clear()

    def __exit__(self, *exc: object) -> None:
        self.close()


class NetnsStar(_Namespaces):
    """A hub namespace and ``n`` leaf namespaces, leaf i linked to the hub by its own veth pair."""

    def __init__(self, n: int) -> None:
        if not 1 <= n <= 254:
            raise ValueError("1..254 leaves")
        tag = f"{os.getpid()}{secrets.token_hex(3)}"
        self.n = n
        self.names = {"hub": f"saavn-{tag}-hub", **{f"leaf{i}": f"saavn-{tag}-l{i}" for i in range(1, n + 1)}}
        self._created: list[str] = []

    @staticmethod
    def hub_addr(i: int) -> str:
        """The hub's address on leaf i's link (what a process in leaf i connects to)."""
        return f"10.231.{i}.1"

    @staticmethod
    def leaf_addr(i: int) -> str:
        return f"10.231.{i}.2"

    def __enter__(self) -> "NetnsStar":
        try:
            self._add_namespaces()
            hub = self.names["hub"]
            _ip("-n", hub, "link", "set", "lo", "up")
            for i in range(1, self.n + 1):
                leaf = self.names[f"leaf{i}"]
                _ip("link", "add", "name", f"veth{i}", "netns", hub, "type", "veth", "peer", "name", "veth0",
                    "netns", leaf)
                for ns, dev, addr in ((hub, f"veth{i}", self.hub_addr(i)), (leaf, "veth0", self.leaf_addr(i))):
                    _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
                    _ip("-n", ns, "link", "set", dev, "up")
                _ip("-n", leaf, "link", "set", "lo", "up")
        except BaseException:
            self.close()
            raise
        return self

    def link_bytes(self, i: int) -> dict[str, int]:
        """rx/tx bytes of the hub's end of leaf i's link (rx = leaf -> hub)."""
        info = json.loads(_ip("-n", self.names["hub"], "-j", "-s", "link", "show", f"veth{i}").stdout)
        stats = info[0]["stats64"]
        return {"rx": int(stats["rx"]["bytes"]), "tx": int(stats["tx"]["bytes"])}

    def pids(self) -> list[int]:
        """Processes still inside any of these namespaces (there must be none before they are deleted)."""
        out: list[int] = []
        for ns in self._created:
            res = _ip("netns", "pids", ns, check=False)
            out += [int(p) for p in res.stdout.split()]
        return out

    def close(self, wait_s: float = 5.0) -> None:
        # a namespace outlives `ip netns del` while a process is still in it: kill stragglers first (tests stop
        # their own processes; this is the safety net that keeps a failed test from leaving hosts behind)
        end = time.monotonic() + wait_s
        while (left := self.pids()) and time.monotonic() < end:
            time.sleep(0.2)
        for pid in left:
            try:
                os.kill(pid, 9)
            except ProcessLookupError:
                pass
        for ns in self._created:
            _ip("netns", "del", ns, check=False)
        self._created.clear()

    def __exit__(self, *exc: object) -> None:
        self.close()
