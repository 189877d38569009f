"""docker/, read without an engine: every COPY source exists, every CMD /
ENTRYPOINT / HEALTHCHECK names an entry point that exists and parses its
arguments, and the compose file wires them up. (tests/test_container_images.py
builds and runs the images where podman can.)"""

from __future__ import annotations

import importlib.util
import json
import shlex
import tomllib
from pathlib import Path

import pytest
import yaml

from pointsss.cli.main import build_parser

REPO = Path(__file__).resolve().parents[1]
DOCKER = REPO / "docker"
KINDS = ("bake", "evaluate")


def instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, rest) with line continuations joined and comments dropped."""
    out: list[tuple[str, str]] = []
    pending = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        line = pending + line
        pending = ""
        word, _, rest = line.partition(" ")
        out.append((word.upper(), rest.strip()))
    assert not pending, f"{path.name} ends inside a continued line"
    return out


def exec_form(text: str) -> list[str]:
    value = json.loads(text)
    assert isinstance(value, list) and value and all(isinstance(v, str) for v in value), text
    return value


def check_entry(argv: list[str]) -> None:
    """The program exists and takes these arguments."""
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    if argv[0] == "pointsss":
        assert "pointsss" in scripts
        build_parser().parse_args(argv[1:])  # SystemExit on a bad argument
    elif argv[0] in ("python", "python3"):
        assert argv[1] == "-m", argv
        module = argv[2]
        assert importlib.util.find_spec(module) is not None, f"module {module} does not exist"
        if module == "pointsss.services.healthcheck":
            from pointsss.services.healthcheck import build_parser as hc_parser

            hc_parser().parse_args(argv[3:])
    else:
        pytest.fail(f"unknown entry point {argv[0]!r}")


@pytest.mark.parametrize("kind", KINDS)
def test_dockerfile_is_multistage_non_root_with_health_and_real_sources(kind):
    path = DOCKER / f"Dockerfile.{kind}"
    ins = instructions(path)
    stages = [rest for word, rest in ins if word == "FROM"]
    assert len(stages) >= 2, "multi-stage: build, then runtime"
    names = {s.split()[-1] for s in stages if " AS " in s.upper()}
    copies = 0
    for word, rest in ins:
        if word != "COPY":
            continue
        parts = shlex.split(rest)
        flags = [p for p in parts if p.startswith("--")]
        srcs = [p for p in parts if not p.startswith("--")][:-1]
        assert srcs, rest
        if any(f.startswith("--from=") for f in flags):
            assert flags[0].split("=", 1)[1] in names, rest
            continue
        for src in srcs:
            assert (REPO / src).exists(), f"{path.name}: COPY source {src} does not exist"
            copies += 1
    assert copies >= 5
    users = [rest for word, rest in ins if word == "USER"]
    assert users and users[-1] not in ("root", "0"), "the runtime runs as a non-root user"
    health = [rest for word, rest in ins if word == "HEALTHCHECK"]
    assert len(health) == 1
    hc = exec_form(health[0][health[0].index("CMD") + 3:].strip())
    check_entry(hc)
    entry = exec_form(next(rest for word, rest in reversed(ins) if word in ("ENTRYPOINT", "CMD")))
    check_entry(entry)
    assert entry[1:3] == ["serve", kind]
    args = build_parser().parse_args(entry[1:])
    assert args.host == "0.0.0.0"
    exposed = [rest for word, rest in ins if word == "EXPOSE"]
    assert exposed == [str(args.port)]
    assert hc[hc.index("--port") + 1] == str(args.port)


def test_compose_wires_both_services_and_a_sample_render_to_one_shared_volume():
    doc = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    services = doc["services"]
    built: dict[str, str] = {}
    ports: dict[str, int] = {}
    for name, svc in services.items():
        if "build" in svc:
            dockerfile = DOCKER.parent / svc["build"]["dockerfile"]
            assert (DOCKER / svc["build"]["context"]).resolve() == REPO
            assert dockerfile.is_file(), dockerfile
            built[svc["image"]] = dockerfile.name
            entry = exec_form(next(rest for word, rest in reversed(instructions(dockerfile))
                                   if word == "ENTRYPOINT"))
            ports[name] = build_parser().parse_args(entry[1:]).port
    assert set(built.values()) == {"Dockerfile.bake", "Dockerfile.evaluate"}
    volume_users = [n for n, s in services.items() if "data:/data" in s.get("volumes", [])]
    assert {"bake", "sample"} <= set(volume_users) and sum(n.startswith("evaluate") for n in volume_users) >= 2
    assert "data" in doc["volumes"]
    sample = services["sample"]
    assert sample["image"] in built
    assert all(c["condition"] == "service_healthy" for c in sample["depends_on"].values())
    argv = sample["entrypoint"]
    check_entry(argv)
    assert argv[1] == "render" and (REPO / "examples" / Path(argv[2]).name).is_file()
    bake_addr = argv[argv.index("--bake-service") + 1]
    workers = argv[argv.index("--workers") + 1].split(",")
    for addr in [bake_addr, *workers]:
        host, port = addr.rsplit(":", 1)
        assert host in ports and ports[host] == int(port), addr
    report = services["report"]
    check_entry(report["entrypoint"])
    assert report["depends_on"]["sample"]["condition"] == "service_completed_successfully"
