"""The CPUs a task may use, and the thread count every pool of the pipeline follows.

A farm gives a task some CPUs by the process's CPU affinity (taskset, a
cpuset cgroup, a scheduler's core binding) or by a CPU quota (cgroup v2
``cpu.max``, cgroup v1 ``cpu.cfs_quota_us`` / ``cpu.cfs_period_us``: Docker's
``--cpus``, Kubernetes' CPU limit, systemd's CPUQuota). ``os.cpu_count()``
sees neither; ``allotted_cpus()`` sees both.

``thread_count()`` is the thread count of "0 threads" (the default) in the
integrator, the k-NN search, the ray queries and the samplers: the count set
by ``--threads`` (``$POINTSSS_THREADS``, inherited by worker processes), else
the allotted CPUs. ``thread_environment()`` sets that count, and the thread
counts of OpenMP and the BLAS numpy links (OpenBLAS, MKL), in the environment:
a worker process started inside it reads them before it loads numpy.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
from pathlib import Path
from typing import Iterator

#: the thread count of this process and the workers it starts (set by --threads)
THREADS_ENV = "POINTSSS_THREADS"
#: the thread counts of OpenMP and numpy's BLAS, read once when the library loads
BLAS_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _affinity_cpus() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _read(path: Path) -> str | None:
    try:
        return path.read_text().strip()
    except (OSError, UnicodeDecodeError):
        return None


def _v2_quota(folder: Path, root: Path) -> float | None:
    """The smallest cpu.max quota from ``folder`` up to the cgroup v2 root, in CPUs."""
    best = None
    probe = folder
    while True:
        text = _read(probe / "cpu.max")
        if text:
            parts = text.split()
            if len(parts) == 2 and parts[0] != "max":
                with contextlib.suppress(ValueError, ZeroDivisionError):
                    cpus = int(parts[0]) / int(parts[1])
                    if cpus > 0:
                        best = cpus if best is None else min(best, cpus)
        if probe == root or probe.parent == probe:
            return best
        probe = probe.parent


def _v1_quota(folder: Path) -> float | None:
    quota, period = _read(folder / "cpu.cfs_quota_us"), _read(folder / "cpu.cfs_period_us")
    with contextlib.suppress(TypeError, ValueError, ZeroDivisionError):
        q, p = int(quota or ""), int(period or "")
        if q > 0 and p > 0:
            return q / p
    return None


def cgroup_cpu_quota(proc_cgroup: str | None = None, fs_root: str | os.PathLike[str] = "/sys/fs/cgroup") -> float | None:
    """The CPU quota of this process's cgroup in CPUs (1.5 for ``cpu.max`` = "150000 100000"), or None
    when there is none. ``proc_cgroup`` is the text of /proc/self/cgroup (read when None)."""
    text = _read(Path("/proc/self/cgroup")) if proc_cgroup is None else proc_cgroup
    if not text:
        return None
    root = Path(fs_root)
    quotas = []
    for line in text.splitlines():
        hid, _, rest = line.partition(":")
        controllers, _, path = rest.partition(":")
        rel = path.strip().lstrip("/")
        if hid == "0" and controllers == "":  # cgroup v2 (unified)
            for base in (root, root / "unified"):
                folder = base / rel
                # inside a container the cgroup named by the host's path is the mount's root
                quota = _v2_quota(folder if folder.is_dir() else base, base)
                if quota is not None:
                    quotas.append(quota)
        elif "cpu" in controllers.split(","):  # cgroup v1
            for name in (controllers, "cpu", "cpu,cpuacct", "cpuacct,cpu"):
                base = root / name
                quota = _v1_quota(base / rel if (base / rel).is_dir() else base)
                if quota is not None:
                    quotas.append(quota)
    return min(quotas) if quotas else None


@functools.lru_cache(maxsize=1)
def _own_quota() -> float | None:
    return cgroup_cpu_quota()


def allotted_cpus() -> int:
    """The CPUs this process may use: its CPU affinity, capped by its cgroup's CPU quota (rounded up)."""
    cpus = _affinity_cpus()
    quota = _own_quota()
    if quota is not None:
        cpus = min(cpus, max(1, math.ceil(quota - 1e-9)))
    return max(1, cpus)


def thread_count(requested: int = 0) -> int:
    """``requested`` when above 0, else the count set by --threads ($POINTSSS_THREADS), else allotted_cpus()."""
    if requested and int(requested) > 0:
        return int(requested)
    with contextlib.suppress(ValueError):
        env = int(os.environ.get(THREADS_ENV, "") or 0)
        if env > 0:
            return env
    return allotted_cpus()


def _thread_env(threads: int, explicit: bool) -> dict[str, str]:
    """The variables to set: ours always; OpenMP's and the BLAS's when given on the command line, or unset."""
    n = str(max(1, int(threads)))
    env = {THREADS_ENV: n}
    for name in BLAS_ENV:
        if explicit or not os.environ.get(name):
            env[name] = n
    return env


def limit_threads(threads: int, *, explicit: bool = True) -> dict[str, str]:
    """Set the thread count of this process (and of the processes it starts) for good; returns what was set.
    Call it before numpy loads for the BLAS count to take effect in this process."""
    env = _thread_env(threads, explicit)
    os.environ.update(env)
    return env


@contextlib.contextmanager
def thread_environment(threads: int, *, explicit: bool = True) -> Iterator[dict[str, str]]:
    """limit_threads() for the duration of a block (worker processes started in it inherit the counts)."""
    env = _thread_env(threads, explicit)
    before = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield env
    finally:
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
