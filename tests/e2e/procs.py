"""Helpers of the end-to-end tests: bapcast processes (optionally in a network namespace),
their HTTP endpoints, waiting on conditions, and clean shutdown."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

CLIP = Path(__file__).resolve().parents[3] / "shared" / "data" / "mocap" / "07_01.bvh"
needs_clip = pytest.mark.skipif(not CLIP.exists(), reason="../shared/data/mocap is not present")
REPO = Path(__file__).resolve().parents[2]

_FETCH = ("import sys, urllib.request as u\n"
          "try:\n"
          "    sys.stdout.buffer.write(u.urlopen(sys.argv[1], timeout=5).read())\n"
          "except Exception:\n"
          "    sys.exit(1)\n")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(pred, timeout: float, what: str):
    """Poll ``pred`` until it returns something truthy; fail naming ``what`` on timeout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.25)
    pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")


class Processes:
    """bapcast processes started by a test; ``close()`` stops every one still running."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.logs.mkdir(parents=True, exist_ok=True)
        self.procs: list[tuple[str, subprocess.Popen]] = []

    def start(self, name: str, *args: str, ns: str | None = None) -> subprocess.Popen:
        """Start ``bapcast ARGS`` (in namespace ``ns``), output to ``<logs>/<name>.log``."""
        cmd = [sys.executable, "-m", "shared.cli", *args]
        if ns is not None:
            cmd = ["ip", "netns", "exec", ns, *cmd]
        env = dict(os.environ, PYOPENGL_PLATFORM="osmesa")
        log = open(self.logs / f"{name}.log", "ab")  # noqa: SIM115 (closed in close())
        p = subprocess.Popen(cmd, env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
        p.log_file = log
        p.log_path = self.logs / f"{name}.log"
        self.procs.append((name, p))
        return p

    def log(self, p: subprocess.Popen) -> str:
        p.log_file.flush()
        return p.log_path.read_text(errors="replace")

    def stop(self, p: subprocess.Popen, sig=signal.SIGINT, timeout: float = 15) -> int:
        if p.poll() is None:
            p.send_signal(sig)
        try:
            return p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            pytest.fail(f"{p.args} did not stop within {timeout} s of {sig!r}")
        return p.returncode

    def close(self) -> None:
        for _, p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for _, p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            p.log_file.close()


def http_get(url: str, ns: str | None = None) -> bytes | None:
    """GET ``url`` (from inside namespace ``ns`` when given); None when it fails."""
    if ns is None:
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                return r.read()
        except OSError:
            return None
    r = subprocess.run(["ip", "netns", "exec", ns, sys.executable, "-c", _FETCH, url],
                       capture_output=True, timeout=10, check=False)
    return r.stdout if r.returncode == 0 else None


def stats(url: str, ns: str | None = None) -> dict | None:
    body = http_get(url + "/stats", ns)
    try:
        return json.loads(body) if body else None
    except ValueError:
        return None
