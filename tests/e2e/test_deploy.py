"""docker/: the compose file's and the Dockerfiles' commands are real bapcast command lines.

No Docker engine is needed: the commands are read from the files (JSON lists, as the files
write them), parsed by the CLI's own parser, run with ``--help``, and the router's exact
command is run briefly in a network namespace of its own when the test runs as root.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess

import pytest

from shared.cli import _parser
from tests.e2e.procs import REPO, Processes, wait_for

DOCKER = REPO / "docker"


def compose_commands() -> dict[str, list[str]]:
    """``{service: command}`` of docker/compose.yaml (its commands are JSON flow lists)."""
    services, current, in_services = {}, None, False
    for line in (DOCKER / "compose.yaml").read_text().splitlines():
        if re.match(r"^\S", line):
            in_services = line.startswith("services:")
            continue
        m = re.match(r"^  ([A-Za-z0-9_-]+):\s*$", line)
        if in_services and m:
            current = m.group(1)
            continue
        m = re.match(r"^    command:\s*(\[.*\])\s*$", line)
        if in_services and current and m:
            services[current] = json.loads(m.group(1))
    return services


def dockerfile_commands() -> dict[str, list[str]]:
    out = {}
    for path in sorted(DOCKER.glob("Dockerfile.*")):
        cmd = [line for line in path.read_text().splitlines() if line.startswith("CMD ")]
        assert len(cmd) == 1, path
        out[path.suffix[1:]] = json.loads(cmd[0][4:])
    return out


def test_compose_runs_router_encoder_and_decoder_through_the_router():
    cmds = compose_commands()
    assert set(cmds) == {"router", "encoder", "decoder"}
    parser = _parser()
    parsed = {name: parser.parse_args(cmd[1:]) for name, cmd in cmds.items()}
    assert all(cmd[0] == "bapcast" for cmd in cmds.values())
    assert [parsed[n].command for n in ("router", "encoder", "decoder")] == \
        ["router", "encode", "decode"]
    port = parsed["router"].listen[0].rsplit(":", 1)[1]
    assert parsed["encoder"].connect == [f"tcp/router:{port}"]
    assert parsed["decoder"].connect == [f"tcp/router:{port}"]
    assert parsed["encoder"].stream == parsed["decoder"].stream
    text = (DOCKER / "compose.yaml").read_text()
    http_port = parsed["decoder"].http.rsplit(":", 1)[1]
    assert f':{http_port}"]' in text  # the published port is the one the decoder serves
    for service in cmds:
        assert f"dockerfile: docker/Dockerfile.{service}" in text
        assert (DOCKER / f"Dockerfile.{service}").exists()


def test_dockerfile_commands_parse_and_their_subcommands_help(capsys):
    parser = _parser()
    cmds = dockerfile_commands()
    assert set(cmds) == {"router", "encoder", "decoder"}
    for cmd in [*cmds.values(), *compose_commands().values()]:
        assert cmd[0] == "bapcast"
        parser.parse_args(cmd[1:])  # SystemExit (a failure) on an unknown option
        with pytest.raises(SystemExit) as info:
            _parser().parse_args([cmd[1], "--help"])
        assert info.value.code == 0 and "--connect" in capsys.readouterr().out


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root (a network namespace for port 7447)")
def test_the_router_service_command_runs_and_stops_on_sigterm(tmp_path):
    ns = f"bcdeploy{os.getpid() % 100000}"
    add = subprocess.run(["ip", "netns", "add", ns], capture_output=True, text=True, check=False)
    if add.returncode != 0:
        pytest.skip(f"ip netns is unavailable: {add.stderr.strip()}")
    procs = Processes(tmp_path / "logs")
    try:
        subprocess.run(["ip", "-n", ns, "link", "set", "lo", "up"], check=True)
        cmd = compose_commands()["router"]
        router = procs.start("router", *cmd[1:], ns=ns)
        wait_for(lambda: "zenoh router listening on tcp/0.0.0.0:7447" in procs.log(router), 30,
                 "the router to listen")
        assert procs.stop(router, signal.SIGTERM) == 0
        assert "Traceback" not in procs.log(router)
    finally:
        procs.close()
        subprocess.run(["ip", "netns", "del", ns], capture_output=True, check=False)
