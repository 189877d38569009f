"""The two images of docker/ built and run for real, with podman.

No image registry is needed: the base (debian:bookworm-slim, which both
Dockerfiles start from) is made by debootstrap from Debian 12 packages and
imported into a podman store of this test's own. Then:

- both images build (docker/Dockerfile.bake, docker/Dockerfile.evaluate);
- the evaluate image, run as the `pointsss` command, renders a procedural
  shot in a bind-mounted folder, and the frame matches the same render done
  in-process here;
- the bake image and the evaluate image serve gRPC on 127.0.0.1 and a client
  here renders the shot through them, with the same frame again.

Cached between runs under POINTSSS_IMAGE_CACHE (default: a folder in the
system's temporary directory): the base rootfs tarball and the podman store
(images and build layers). A cold run (debootstrap, Debian packages, every
Python wheel, the C++ core) took 11 minutes on a 2-core machine, one after a change to
the sources 4 minutes, a warm run 75 s (docs/farm.md, "Container images, built and run for real"). The cases skip, saying why,
where podman, runc or debootstrap is missing or cannot run a container.
"""

from __future__ import annotations

import os
import secrets
import shutil
import socket
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from scenes import make_plane_stage

REPO = Path(__file__).resolve().parents[1]
BASE = "docker.io/library/debian:bookworm-slim"  # what `FROM debian:bookworm-slim` resolves to
SUITE = "bookworm"
IMAGES = {"bake": "localhost/pointsss-bake:test", "evaluate": "localhost/pointsss-evaluate:test"}
PORTS = {"bake": 50051, "evaluate": 50052}
RES = (32, 24)
CAMERA = "/World/Camera"
SETTINGS = dict(resolution=RES, camera=CAMERA, spacing=0.1, time_metadata=False)
MATERIAL = dict(color=(0.8, 0.5, 0.3), radius=(1.0, 0.5, 0.25), scale=0.2)
BUILD_TIMEOUT_S = 2400  # a cold build: debootstrap, packages, wheels and the C++ core
RUN_TIMEOUT_S = 300

pytestmark = [pytest.mark.slow, pytest.mark.timeout(BUILD_TIMEOUT_S + 3 * RUN_TIMEOUT_S)]


def _cache_dir() -> Path:
    path = Path(os.environ.get("POINTSSS_IMAGE_CACHE") or Path(tempfile.gettempdir()) / f"pointsss-images-{os.getuid()}")
    path.mkdir(parents=True, exist_ok=True)
    return path


def _pid_max() -> int:
    try:
        return int(Path("/proc/sys/kernel/pid_max").read_text())
    except (OSError, ValueError):
        return 32768


def _containers_conf(cache: Path) -> Path:
    """podman's settings for this store: runc (crun refuses a host with both cgroup versions mounted), cgroupfs,
    and ulimits no higher than this process has (a root without CAP_SYS_RESOURCE cannot raise them, and
    podman's defaults would)."""
    import resource

    nofile = resource.getrlimit(resource.RLIMIT_NOFILE)[1]
    nproc = min(resource.getrlimit(resource.RLIMIT_NPROC)[1], _pid_max())
    conf = cache / "containers.conf"
    conf.write_text(f'[containers]\ndefault_ulimits = ["nofile={nofile}:{nofile}", "nproc={nproc}:{nproc}"]\n'
                    '[engine]\nruntime = "runc"\ncgroup_manager = "cgroupfs"\nevents_logger = "file"\n')
    return conf


class Podman:
    """podman with a store of its own under the cache folder."""

    def __init__(self, cache: Path) -> None:
        self.cache = cache
        self.env = {**os.environ, "CONTAINERS_CONF": str(_containers_conf(cache))}
        self.base = ["podman", "--root", str(cache / "storage"), "--runroot", str(cache / "run")]

    def __call__(self, *args: str, timeout: float = RUN_TIMEOUT_S, check: bool = True,
                 input: bytes | None = None) -> subprocess.CompletedProcess:
        proc = subprocess.run([*self.base, *args], env=self.env, capture_output=True, timeout=timeout, input=input)
        if check and proc.returncode != 0:
            raise AssertionError(f"podman {' '.join(args[:3])} ... exited {proc.returncode}:\n"
                                 f"{proc.stderr.decode(errors='replace')[-4000:]}")
        return proc

    def has_image(self, ref: str) -> bool:
        return self("image", "exists", ref, check=False).returncode == 0


def _base_image(podman: Podman) -> None:
    """debian:bookworm-slim from Debian's packages (debootstrap --variant=minbase), once per cache."""
    if podman.has_image(BASE):
        return
    tarball = podman.cache / f"debian-{SUITE}-minbase.tar"
    if not tarball.is_file():
        rootfs = Path(tempfile.mkdtemp(prefix="rootfs-", dir=podman.cache))
        try:
            proc = subprocess.run(["debootstrap", "--variant=minbase", SUITE, str(rootfs)], capture_output=True,
                                  timeout=BUILD_TIMEOUT_S)
            if proc.returncode != 0:
                pytest.skip(f"debootstrap {SUITE} failed (exit {proc.returncode}): "
                            f"{proc.stderr.decode(errors='replace').strip().splitlines()[-1:]}")
            partial = tarball.with_name(f"{tarball.name}.{os.getpid()}.partial")  # two test runs may race here
            subprocess.run(["tar", "-C", str(rootfs), "-cf", str(partial), "."], check=True, timeout=RUN_TIMEOUT_S)
            partial.rename(tarball)
        finally:
            shutil.rmtree(rootfs, ignore_errors=True)
    podman("import", str(tarball), BASE)


def _ca_bundle() -> str | None:
    """The CA bundle this machine's pip trusts, for a build behind a TLS-signing proxy (a build secret)."""
    for path in (os.environ.get("PIP_CERT"), os.environ.get("SSL_CERT_FILE"), "/etc/ssl/certs/ca-certificates.crt"):
        if path and Path(path).is_file():
            return path
    return None


@pytest.fixture(scope="session")
def podman():
    missing = [tool for tool in ("podman", "runc", "debootstrap") if shutil.which(tool) is None]
    if missing:
        pytest.skip(f"{', '.join(missing)} not installed (apt-get install podman runc debootstrap): the images "
                    "are built and run only where a container engine can run")
    pod = Podman(_cache_dir())
    _base_image(pod)
    probe = pod("run", "--rm", "--network", "none", BASE, "true", check=False)
    if probe.returncode != 0:
        pytest.skip(f"podman cannot run a container here: {probe.stderr.decode(errors='replace').strip()[-500:]}")
    return pod


@pytest.fixture(scope="session")
def images(podman):
    """Both images, built from this checkout (the layers before the sources come from the cache)."""
    times = {}
    secret = _ca_bundle()
    for kind, tag in IMAGES.items():
        t0 = time.monotonic()
        podman("build", "--pull=never", "--format", "docker", "-f", str(REPO / "docker" / f"Dockerfile.{kind}"), "-t", tag,
               *(["--secret", f"id=ca-bundle,src={secret}"] if secret else []), str(REPO), timeout=BUILD_TIMEOUT_S)
        times[kind] = time.monotonic() - t0
    print(f"image build seconds: {times}")
    return IMAGES


@pytest.fixture(scope="session")
def shot(tmp_path_factory):
    """A procedural shot and its in-process render, in a folder the images' user (uid 10001) may write."""
    from pointsss.shot.render import render

    root = tmp_path_factory.mktemp("container-shot")
    root.chmod(0o777)
    stage = make_plane_stage(root / "shot.usda", size=4.0, material_kwargs=MATERIAL)
    local = render(stage, "1", root / "local", tiles=(2, 2), jobs=1, **SETTINGS)
    return root, stage, local[0]


def _pixels(path: Path) -> np.ndarray:
    from pointsss.evaluate.exr import read_exr

    img = read_exr(path)
    return np.stack([img.channels[c] for c in ("R", "G", "B", "A")], -1).astype(np.float64)


def _same_frame(got: Path, want: Path) -> None:
    a, b = _pixels(got), _pixels(want)
    assert a.shape == b.shape == (RES[1], RES[0], 4)
    assert (b[..., 3] > 0.999).any() and b[..., :3].max() > 0, "the reference frame is lit"
    # the images' wheels may be newer than this machine's: the same pixels up to float32 rounding
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def _mount(root: Path) -> list[str]:
    return ["-v", f"{root}:{root}"]  # the same path inside: the records and the services name real paths


def test_the_cli_image_renders_a_shot_in_a_mounted_folder(podman, images, shot):
    root, stage, local = shot
    out = root / "cli"
    t0 = time.monotonic()
    podman("run", "--rm", "--network", "none", *_mount(root), "--entrypoint", "pointsss", images["evaluate"],
           "render", str(stage), "--frames", "1", "--tiles", "2x2", "--out", str(out), "--jobs", "1",
           "--resolution", f"{RES[0]}x{RES[1]}", "--camera", CAMERA, "--spacing", "0.1", "--no-time-metadata")
    print(f"render through the CLI image: {time.monotonic() - t0:.1f} s")
    frame = out / local.name
    assert frame.is_file(), sorted(p.name for p in out.iterdir())
    _same_frame(frame, local)
    for name in ("bake", "tile.0", "tile.3", "assemble", "frame"):
        assert (out / "stats" / "0001" / f"{name}.stats.json").is_file(), name
    # the report of that render, run in the image too
    report = podman("run", "--rm", "--network", "none", *_mount(root), "--entrypoint", "pointsss", images["evaluate"],
                    "report", str(out), "--format", "md")
    assert b"| 1 |" in report.stdout, report.stdout.decode(errors="replace")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_serving(podman: Podman, name: str, inner_port: int, port: int, deadline: float) -> None:
    """Until the server in container ``name`` answers its health check (run inside it, as the image's
    HEALTHCHECK does) and the published port on 127.0.0.1 accepts a connection."""
    while True:
        state = podman("inspect", "--format", "{{.State.Running}}", name, check=False).stdout.strip()
        if state != b"true":
            logs = podman("logs", name, check=False)
            raise AssertionError(f"container {name} stopped: {(logs.stdout + logs.stderr).decode(errors='replace')[-3000:]}")
        health = podman("exec", name, "python", "-m", "pointsss.services.healthcheck", "--port", str(inner_port),
                        check=False)
        if health.returncode == 0:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=2).close()
                return
            except OSError:
                pass
        if time.monotonic() > deadline:
            raise AssertionError(f"container {name} did not serve on 127.0.0.1:{port} in time: "
                                 f"{health.stderr.decode(errors='replace')[-1000:]}")
        time.sleep(1.0)


def test_the_service_images_serve_grpc_on_loopback_and_a_client_renders_through_them(podman, images, shot):
    from pointsss.services.client import render_via_services

    root, stage, local = shot
    token = secrets.token_hex(16)
    suffix = secrets.token_hex(4)
    names = {kind: f"pointsss-test-{suffix}-{kind}" for kind in IMAGES}
    ports = {kind: _free_port() for kind in IMAGES}
    try:
        for kind, name in names.items():
            podman("run", "-d", "--name", name, "-e", f"POINTSSS_TOKEN={token}", *_mount(root),
                   "-p", f"127.0.0.1:{ports[kind]}:{PORTS[kind]}", images[kind], "--root", str(root))
        deadline = time.monotonic() + RUN_TIMEOUT_S
        for kind, name in names.items():
            _wait_serving(podman, name, PORTS[kind], ports[kind], deadline)
        out = root / "services"
        t0 = time.monotonic()
        # the folders this process makes there the services' user writes into (on a farm: one group)
        umask = os.umask(0)
        try:
            frames = render_via_services(stage, "1", out, bake_service=f"127.0.0.1:{ports['bake']}",
                                         workers=[f"127.0.0.1:{ports['evaluate']}"], tiles=(2, 2), token=token,
                                         **SETTINGS)
        finally:
            os.umask(umask)
        print(f"render through the service images: {time.monotonic() - t0:.1f} s")
        assert [p.name for p in frames] == [local.name]
        _same_frame(frames[0], local)
        # the cloud and the tiles were written by the containers' user, not by this process
        assert (out / "clouds" / "0001").stat().st_uid == 10001
        assert (out / "tiles" / "0001" / "tile.0.exr").stat().st_uid == 10001
        # a client with another token is turned away with the services' own error
        from pointsss.services.errors import UnauthenticatedError

        with pytest.raises(UnauthenticatedError, match="token"):
            render_via_services(stage, "1", root / "refused", bake_service=f"127.0.0.1:{ports['bake']}",
                                workers=[f"127.0.0.1:{ports['evaluate']}"], tiles=(1, 1), token="wrong", **SETTINGS)
    finally:
        for name in names.values():
            podman("rm", "-f", "-t", "5", name, check=False)
