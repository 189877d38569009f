"""Properties read from the system, not from what pointsss prints: the
installed console script runs, and a server listens on loopback only."""

from __future__ import annotations

import ipaddress
import subprocess
import sys
from pathlib import Path

import psutil
import pytest

from pointsss.services.local import spawn


def _script() -> Path:
    script = Path(sys.executable).parent / "pointsss"
    if not script.is_file():
        pytest.fail(f"the pointsss console script is not installed beside {sys.executable}")
    return script


def test_the_installed_pointsss_script_runs():
    import pointsss

    script = _script()
    version = subprocess.run([str(script), "--version"], capture_output=True, text=True, timeout=60)
    assert version.returncode == 0 and version.stdout.strip() == f"pointsss {pointsss.__version__}"
    helped = subprocess.run([str(script), "--help"], capture_output=True, text=True, timeout=60)
    assert helped.returncode == 0
    for command in ("render", "bake", "evaluate", "assemble", "submit", "serve", "report", "study"):
        assert command in helped.stdout
    bad = subprocess.run([str(script), "bake", "no-such-stage.usda", "--frame", "1", "--out", "x"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 4 and bad.stderr.count("\n") == 1 and "no-such-stage.usda" in bad.stderr


@pytest.mark.parametrize("kind", ["bake", "evaluate"])
def test_a_server_listens_on_loopback_only_read_from_its_sockets(kind, tmp_path):
    with spawn(kind, roots=[tmp_path]) as server:
        listening = [c for c in psutil.Process(server.process.pid).net_connections(kind="inet")
                     if c.status == psutil.CONN_LISTEN]
        assert listening, "the server has no listening socket"
        for conn in listening:
            addr = ipaddress.ip_address(conn.laddr.ip)
            mapped = getattr(addr, "ipv4_mapped", None)  # ::ffff:127.0.0.1 on a dual-stack socket
            assert (mapped or addr).is_loopback, conn
        assert {c.laddr.port for c in listening} == {server.port}
