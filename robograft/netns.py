"""Hosts on one machine: Linux network namespaces joined by veth pairs on a bridge.

    router     192.0.2.1
    sim host   192.0.2.2
    ctl host   192.0.2.3

The layout of tests/test_multihost.py, for `robograft chaos`: the bridge sits in a fourth
(switch) namespace and every address exists inside the namespaces only, so nothing of a run
ever lands in the machine's own network. A host's link can be cut (`ip link set ... down`)
and given packet loss (an nftables table in its namespace that drops a random share of what
it receives: this kernel has no `tc netem`). Needs root and iproute2; nftables for the loss.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

NET = "192.0.2"
HOSTS = {"router": 1, "sim": 2, "ctl": 3}
LOSS_TABLE = "rgchaos"


class NetnsError(RuntimeError):
    pass


def ip(*args, check=True) -> subprocess.CompletedProcess:
    r = subprocess.run(["ip", *args], capture_output=True, text=True)
    if check and r.returncode != 0:
        raise NetnsError(f"`ip {' '.join(args)}` failed: {r.stderr.strip()}")
    return r


def problem() -> str | None:
    """Why this machine cannot make the hosts, or None."""
    if sys.platform != "linux":
        return f"network namespaces are Linux only (this is {sys.platform})"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2) to make network namespaces"
    if os.geteuid() != 0:
        return "making network namespaces needs root (CAP_SYS_ADMIN); run as root"
    probe = f"rgprobe{os.getpid()}"
    r = ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"`ip netns add` refused here: {r.stderr.strip()}"
    ip("netns", "del", probe, check=False)
    return None


def address(host: str) -> str:
    return f"{NET}.{HOSTS[host]}"


class Hosts:
    """The three hosts; `run(host, argv, log)` starts a process in one of them."""

    def __init__(self, tag: str | None = None):
        self.tag = tag or f"rc{os.getpid() % 100000}"
        self.ns = {h: f"{self.tag}{h}" for h in HOSTS}
        self.switch = f"{self.tag}sw"
        self.dev = {h: f"{self.tag}h{n}" for h, n in HOSTS.items()}  # the host's end of its veth
        self.made: list[str] = []
        try:
            self._make()
        except BaseException:
            self.close()
            raise

    def _make(self) -> None:
        for ns in [self.switch, *self.ns.values()]:
            ip("netns", "add", ns)
            self.made.append(ns)
            ip("-n", ns, "link", "set", "lo", "up")
        ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        ip("-n", self.switch, "link", "set", "br0", "up")
        for h, n in HOSTS.items():
            ns, inner, outer = self.ns[h], self.dev[h], f"{self.tag}s{n}"
            ip("link", "add", inner, "netns", ns, "type", "veth", "peer", "name", outer, "netns", self.switch)
            ip("-n", self.switch, "link", "set", outer, "master", "br0")
            ip("-n", self.switch, "link", "set", outer, "up")
            ip("-n", ns, "addr", "add", f"{NET}.{n}/24", "dev", inner)
            ip("-n", ns, "link", "set", inner, "up")

    def argv(self, host: str, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host], *argv]

    def run(self, host: str, argv: list[str], log: Path, env=None) -> subprocess.Popen:
        with open(log, "ab") as f:
            return subprocess.Popen(self.argv(host, argv), stdout=f, stderr=subprocess.STDOUT, env=env,
                                    start_new_session=True)

    def link(self, host: str, up: bool) -> None:
        ip("-n", self.ns[host], "link", "set", self.dev[host], "up" if up else "down")

    def loss(self, host: str, percent: int | None) -> None:
        """Drop `percent` % of what `host` receives, at random (None: stop dropping)."""
        nft = ["ip", "netns", "exec", self.ns[host], "nft"]
        if percent is None:
            subprocess.run([*nft, "delete", "table", "inet", LOSS_TABLE], capture_output=True)
            return
        if not 0 < percent < 100:
            raise NetnsError(f"packet loss {percent} %: between 1 and 99")
        for cmd in (["add", "table", "inet", LOSS_TABLE],
                    ["add", "chain", "inet", LOSS_TABLE, "c", "{ type filter hook input priority 0; }"],
                    ["add", "rule", "inet", LOSS_TABLE, "c", "numgen", "random", "mod", "100", "<", str(percent),
                     "drop"]):
            r = subprocess.run([*nft, *cmd], capture_output=True, text=True)
            if r.returncode != 0:
                raise NetnsError(f"`nft {' '.join(cmd)}` in {self.ns[host]} failed: {r.stderr.strip()}")

    def pids(self) -> dict[str, list[int]]:
        """host -> the processes still running in its namespace."""
        out = {}
        for h, ns in self.ns.items():
            r = ip("netns", "pids", ns, check=False)
            out[h] = [int(x) for x in r.stdout.split()] if r.returncode == 0 else []
        return out

    def close(self) -> None:
        for ns in reversed(self.made):  # the veth pairs go with their namespaces
            ip("netns", "del", ns, check=False)
        self.made = []

    def left(self) -> list[str]:
        listed = ip("netns", "list", check=False).stdout
        return [ns for ns in [self.switch, *self.ns.values()] if ns in listed.split()]
