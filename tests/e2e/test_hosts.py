"""Separate hosts: network namespaces joined by veth pairs, Zenoh over TCP between them.

Two hosts: the encoder in one namespace, the decoder and its HTTP service in another; the
decoded frames are fetched over HTTP from inside the decoder's namespace. Fan-out: a
``bapcast router`` in a third namespace between the encoder's and the decoders' (no IP route
joins those two, so every packet goes through the router) and three decoders. Needs root and
``ip netns`` (CI runs as root); skipped with the reason otherwise.
"""

from __future__ import annotations

import itertools
import os
import shutil
import signal
import subprocess

import cv2
import numpy as np
import pytest

from tests.e2e.procs import CLIP, Processes, http_get, needs_clip, stats, wait_for

_counter = itertools.count()


def _netns_reason() -> str | None:
    if os.geteuid() != 0:
        return "needs root (network namespaces)"
    if shutil.which("ip") is None:
        return "needs iproute2's ip command"
    name = f"bcprobe{os.getpid() % 100000}"
    r = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True, check=False)
    if r.returncode != 0:
        return f"ip netns is unavailable: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True, check=False)
    return None


_REASON = _netns_reason()
pytestmark = [pytest.mark.skipif(_REASON is not None, reason=_REASON or ""), needs_clip]


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


class Network:
    """Namespaces and veth links made by one test; ``close()`` deletes all of them."""

    def __init__(self) -> None:
        self.tag = f"bc{os.getpid() % 10000}x{next(_counter)}"
        self.subnet = 100 + os.getpid() % 100  # 10.<subnet>.<link>.0/24
        self.namespaces: list[str] = []
        self.links = 0

    def host(self, name: str) -> str:
        ns = f"{self.tag}{name}"
        _ip("netns", "add", ns)
        self.namespaces.append(ns)
        _ip("-n", ns, "link", "set", "lo", "up")
        return ns

    def link(self, a: str, b: str) -> tuple[str, str]:
        """A veth pair between namespaces a and b: their addresses (a's .1, b's .2)."""
        self.links += 1
        n = self.links
        va, vb = f"{self.tag}l{n}a", f"{self.tag}l{n}b"
        _ip("link", "add", va, "type", "veth", "peer", "name", vb)
        addrs = []
        for ns, dev, host in ((a, va, 1), (b, vb, 2)):
            _ip("link", "set", dev, "netns", ns)
            addr = f"10.{self.subnet}.{n}.{host}"
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            addrs.append(addr)
        return addrs[0], addrs[1]

    def close(self) -> None:
        for ns in self.namespaces:  # deleting a namespace deletes its veth ends
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, check=False)


@pytest.fixture
def net(tmp_path):
    network = Network()
    group = Processes(tmp_path / "logs")
    yield network, group
    group.close()  # processes first, then their namespaces
    network.close()
    left = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True,
                          check=False).stdout
    assert network.tag not in left


def _frame_ok(url: str, ns: str, shape=(480, 640, 3)) -> bool:
    body = http_get(url + "/frame.jpg", ns)
    if not body:
        return False
    img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
    return img is not None and img.shape == shape and img.std() > 5


def test_encoder_and_decoder_on_two_hosts(net):
    network, procs = net
    enc_ns, dec_ns = network.host("enc"), network.host("dec")
    enc_addr, _ = network.link(enc_ns, dec_ns)
    ep = f"tcp/{enc_addr}:7447"
    enc = procs.start("encoder", "encode", "--listen", ep, "--mocap", str(CLIP), "--stream",
                      "hosts", ns=enc_ns)
    dec = procs.start("decoder", "decode", "--connect", ep, "--stream", "hosts", "--http",
                      "127.0.0.1:8080", ns=dec_ns)
    url = "http://127.0.0.1:8080"
    st = wait_for(lambda: (s := stats(url, dec_ns)) and s["frames_decoded"] >= 25 and s, 60,
                  "25 frames decoded in the decoder's namespace")
    assert st["bdp_received"] and st["packets_corrupt"] == 0 and st["packets_lost"] == 0
    assert st["bitrate_kbps"] > 0
    wait_for(lambda: _frame_ok(url, dec_ns), 20, "a decoded image")
    for p in (dec, enc):
        assert procs.stop(p) == 0
        assert "Traceback" not in procs.log(p)


def test_fan_out_through_a_router_to_three_decoders(net, tmp_path):
    network, procs = net
    small = tmp_path / "small.toml"  # three renderers on a small CI machine: small frames
    small.write_text("[decoder]\nwidth = 320\nheight = 240\n")
    enc_ns, router_ns, dec_ns = network.host("enc"), network.host("rtr"), network.host("dec")
    router_a, _ = network.link(router_ns, enc_ns)  # 10.s.1.1 router, .2 encoder
    router_b, _ = network.link(router_ns, dec_ns)  # 10.s.2.1 router, .2 decoders
    router = procs.start("router", "router", "--listen", "tcp/0.0.0.0:7447", ns=router_ns)
    enc = procs.start("encoder", "encode", "--connect", f"tcp/{router_a}:7447", "--mocap",
                      str(CLIP), "--stream", "fan", ns=enc_ns)
    decs = [procs.start(f"decoder{k}", "decode", "--connect", f"tcp/{router_b}:7447",
                        "--stream", "fan", "--http", f"127.0.0.1:{8081 + k}", "--config",
                        str(small), ns=dec_ns)
            for k in range(3)]
    urls = [f"http://127.0.0.1:{8081 + k}" for k in range(3)]
    seen = []
    for url in urls:
        st = wait_for(lambda u=url: (s := stats(u, dec_ns)) and s["frames_decoded"] >= 10 and s,
                      90, f"10 frames at {url} in the decoders' namespace")
        assert st["bdp_received"] and st["packets_corrupt"] == 0
        wait_for(lambda u=url: _frame_ok(u, dec_ns, (240, 320, 3)), 20,
                 f"a decoded image at {url}")
        seen.append(st["stream_id"])
    assert len(set(seen)) == 1 and seen[0] is not None  # one stream, fanned out
    # The router stops cleanly on SIGTERM; the rest on Ctrl-C.
    assert procs.stop(router, signal.SIGTERM) == 0
    assert "Traceback" not in procs.log(router)
    for p in (*decs, enc):
        assert procs.stop(p) == 0
        assert "Traceback" not in procs.log(p)
