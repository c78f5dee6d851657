"""Linux network namespaces joined by a veth link, so tests can run services as separate "hosts".

    with NetnsPair() as net:                    # skips the test where `ip netns add` is not permitted
        router = net.popen("a", [python, "-m", "saavn_common.bus.router", "--listen", f"tcp/{net.addr_a}:7447"])
        worker = net.popen("b", [python, ..., "--connect", f"tcp/{net.addr_a}:7447"])

Namespace "a" holds 10.231.0.1/24 and "b" 10.231.0.2/24 on the two ends of one veth pair, each with its own
loopback; nothing else is routed, so the only way between them is the link. Names carry the pid and a random
suffix, and the veth ends are created directly inside their namespaces, so parallel tests never collide.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
from typing import Sequence

import pytest

SUBNET = "10.231.0"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=check)


class NetnsPair:
    def __init__(self, delay_ms: float | None = None) -> None:
        tag = f"{os.getpid()}{secrets.token_hex(3)}"
        self.names = {"a": f"saavn-{tag}-a", "b": f"saavn-{tag}-b"}
        self.addr_a, self.addr_b = f"{SUBNET}.1", f"{SUBNET}.2"
        self.delay_ms = delay_ms
        self._created: list[str] = []

    def __enter__(self) -> "NetnsPair":
        if shutil.which("ip") is None:
            pytest.skip("network namespace test needs iproute2 (`ip`), not installed here")
        try:
            for ns in self.names.values():
                res = _ip("netns", "add", ns, check=False)
                if res.returncode != 0:
                    pytest.skip(f"`ip netns add` not permitted here: {res.stderr.strip()}")
                self._created.append(ns)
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

    def command(self, side: str, cmd: Sequence[str]) -> list[str]:
        return ["ip", "netns", "exec", self.names[side], *cmd]

    def popen(self, side: str, cmd: Sequence[str], **kw) -> subprocess.Popen:
        kw.setdefault("stdout", subprocess.PIPE)
        kw.setdefault("stderr", subprocess.STDOUT)
        kw.setdefault("text", True)
        return subprocess.Popen(self.command(side, cmd), **kw)

    def run(self, side: str, cmd: Sequence[str], **kw) -> subprocess.CompletedProcess:
        kw.setdefault("capture_output", True)
        kw.setdefault("text", True)
        kw.setdefault("timeout", 60)
        return subprocess.run(self.command(side, cmd), **kw)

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
