"""Logs a farm can read (timestamped or JSON lines, -v/-q/--log-level, OpenJD progress lines) and the thread
counts (--threads; defaults from the CPUs a task was allotted)."""

from __future__ import annotations

import json
import logging
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pointsss import log
from pointsss.cli.main import main as cli_main
from pointsss.farm import task as farm_task
from pointsss.resources import BLAS_ENV, THREADS_ENV, allotted_cpus, cgroup_cpu_quota, thread_count
from scenes import make_plane_stage

MATERIAL = dict(color=(0.8, 0.5, 0.3), radius=(1.0, 0.5, 0.25), scale=0.2)
VIEW = ["--resolution", "32x24", "--camera", "/World/Camera"]
EXE = str(Path(sys.executable).with_name("pointsss"))
#: a log line: ISO 8601 UTC timestamp, level, logger
LINE = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z (DEBUG|INFO|WARNING|ERROR) +[\w.]+: ")
#: the Open Job Description stdout messages (openjd-sessions' filter: "^openjd_(kind): (.+)$")
OPENJD = re.compile(r"^openjd_(progress|status|fail): (.+)$")


@pytest.fixture(autouse=True)
def _thread_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """--threads sets these for the process: put them back after each test."""
    for name in (THREADS_ENV, *BLAS_ENV, log.OPENJD_ENV):
        monkeypatch.delenv(name, raising=False)


@pytest.fixture(autouse=True)
def _reset_logging():
    yield
    log.configure()  # the next test starts from the defaults


@pytest.fixture(scope="module")
def shot(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, Path]:
    base = tmp_path_factory.mktemp("logs")
    stage = make_plane_stage(base / "sh030.usda", size=4.0, material_kwargs=MATERIAL)
    cloud = base / "cloud"
    assert cli_main(["-q", "bake", stage, "--frame", "1", "--out", str(cloud), *VIEW, "--spacing", "0.1",
                     "--quiet"]) == 0
    return stage, cloud


def _evaluate(shot, tmp_path: Path, *options: str, threads: list[str] = ()) -> int:
    stage, cloud = shot
    return cli_main([*options, "evaluate", stage, "--frame", "1", "--cloud", str(cloud), "--tile", "0", "--tiles", "2x1",
                     "--out", str(tmp_path / "tile.0.exr"), *VIEW, *threads])


def _lines_while_running(cmd: list[str], cwd: Path) -> list[tuple[str, bool]]:
    """The merged output of ``cmd``, read as it comes: (line, the process was still running when it came)."""
    lines = []
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=cwd,
                          env={k: v for k, v in os.environ.items() if k != log.OPENJD_ENV}) as proc:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append((line.rstrip("\n"), proc.poll() is None))
        assert proc.wait(timeout=600) == 0, "\n".join(text for text, _ in lines)[-3000:]
    return lines


# ---------------------------------------------------------------------------------------------- text lines


def test_redirected_render_logs_timestamped_progress_during_the_run(shot, tmp_path: Path) -> None:
    stage, _ = shot
    out = tmp_path / "render"
    lines = _lines_while_running([EXE, "render", stage, "--frames", "1-2", "--tiles", "2x1", "--out", str(out),
                                  *VIEW, "--spacing", "0.1", "--jobs", "1", "--threads", "1"], tmp_path)
    logged = [(text, running) for text, running in lines if LINE.match(text)]
    assert logged, lines
    # a bake finished: its line came while the frames were still rendering, not all at the end
    baked = [running for text, running in logged if "render: bake frame 1" in text]
    assert baked and baked[0], logged
    assert "1 worker process x 1 thread" in logged[0][0]
    assert any("8/8 tasks (100%)" in text for text, _ in logged)  # the last step, whatever came just before
    # the result line once: the log's last line carries it (a terminal gets it plain, under the bar)
    assert [text for text, _ in lines if "rendered 2 frames" in text] == [logged[-1][0]]
    # --threads 1 reached the workers' integrators and ray queries
    for f in ("0001", "0002"):
        for name in ("bake", "tile.0", "tile.1"):
            record = json.loads((out / "stats" / f / f"{name}.stats.json").read_text())
            assert record["settings"]["threads"] == 1, (f, name)
    assert not any(OPENJD.match(text) for text, _ in lines)  # no OpenJD lines outside a session


def test_redirected_study_logs_each_step_as_it_starts(tmp_path: Path) -> None:
    from pxr import Gf, Sdf, Usd, UsdRender

    stage = make_plane_stage(tmp_path / "sh040.usda", size=4.0, material_kwargs=MATERIAL)
    usd = Usd.Stage.Open(stage)  # the study takes its camera and image size from the render settings
    settings = UsdRender.Settings.Define(usd, "/Render/Settings")
    settings.CreateCameraRel().SetTargets([Sdf.Path("/World/Camera")])
    settings.CreateResolutionAttr(Gf.Vec2i(32, 24))
    usd.SetMetadata("renderSettingsPrimPath", "/Render/Settings")
    usd.GetRootLayer().Save()
    lines = _lines_while_running([EXE, "study", stage, "--frame", "1", "--out", str(tmp_path / "study"),
                                  "--spacing", "0.4", "--reference-density", "4", "--densities", "1,1/4",
                                  "--disk-scales", "2"], tmp_path)
    steps = [(text, running) for text, running in lines if LINE.match(text) and " study: " in text]
    assert len(steps) >= 4, lines
    assert all(running for _, running in steps[:-1])
    assert any("bake reference frame 1" in text for text, _ in steps)
    assert any("evaluate" in text for text, _ in steps)


def test_json_lines_carry_time_level_phase_fraction_frame_tile_message(shot, tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    assert _evaluate(shot, tmp_path, "--log-format", "json", threads=["--threads", "1"]) == 0
    captured = capsys.readouterr()
    assert captured.err == ""
    records = [json.loads(line) for line in captured.out.splitlines() if line.startswith("{")]
    assert len(records) >= 4
    for r in records:
        assert set(r) >= {"time", "level", "phase", "fraction", "frame", "tile", "message"}
        assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z", r["time"])
        assert r["level"] == "info" and r["logger"] == "evaluate"
        assert r["tile"] == 0 and r["frame"] == 1
    phases = [r["phase"] for r in records]
    assert phases[0] == "start" and phases[-1] == "done"
    assert {"camera_rays", "irradiance", "traversal"} <= set(phases)
    fractions = [r["fraction"] for r in records if r["fraction"] is not None]
    assert fractions == sorted(fractions) and 0.0 <= fractions[0] and fractions[-1] == 1.0
    assert "shading points" in captured.out  # the result line stays on stdout


def test_quiet_silences_progress_and_verbose_adds_debug(shot, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    assert _evaluate(shot, tmp_path, "-q") == 0
    quiet = capsys.readouterr()
    assert quiet.err == "" and quiet.out.startswith("tile 0 -> ") and quiet.out.count("\n") == 1
    assert _evaluate(shot, tmp_path, "--log-level", "warning") == 0
    assert capsys.readouterr().out.count("\n") == 1

    assert _evaluate(shot, tmp_path) == 0
    normal = [line for line in capsys.readouterr().out.splitlines() if LINE.match(line)]
    assert len(normal) >= 4 and not any(" DEBUG " in line for line in normal)
    assert _evaluate(shot, tmp_path, "-v") == 0
    verbose = [line for line in capsys.readouterr().out.splitlines() if LINE.match(line)]
    assert any(" DEBUG " in line for line in verbose) and len(verbose) > len(normal)
    assert _evaluate(shot, tmp_path, "--log-level", "debug") == 0  # an option's value is not the subcommand
    assert any(" DEBUG " in line for line in capsys.readouterr().out.splitlines())


def test_a_bad_log_option_is_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["--log-level", "loud", "inspect", "x"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--log-level" in err and "loud" in err
    assert cli_main(["--log-format", "xml", "inspect", "x"]) == 2
    assert "--log-format" in capsys.readouterr().err


def test_progress_lines_at_each_phase_and_at_most_every_five_seconds() -> None:
    class Keep(logging.Handler):
        def __init__(self) -> None:
            super().__init__()
            self.records: list[logging.LogRecord] = []

        def emit(self, record: logging.LogRecord) -> None:
            self.records.append(record)

    logger = logging.getLogger("pointsss.test_throttle")
    keep = Keep()
    logger.addHandler(keep)
    logger.setLevel(logging.DEBUG)
    now = [0.0]
    task = log.ProgressLog(logger, weights=log.TILE_PHASES, enabled=True, clock=lambda: now[0])
    try:
        for i in range(100):  # 100 steps of camera rays over 10 s
            now[0] = i * 0.1
            task.counted("camera_rays", i + 1, 100)
        task.counted("irradiance", 1, 2)
        task.counted("irradiance", 2, 2)
        task.counted("traversal", 1, 2)  # a new phase, then its last step within 5 s: 100 %, at INFO too
        now[0] += 1.0
        task.counted("traversal", 2, 2)
    finally:
        logger.removeHandler(keep)
    info = [r for r in keep.records if r.levelno == logging.INFO]
    # at 0 s, 5 s, a new phase, a new phase, the end
    assert [r.phase for r in info] == ["camera_rays", "camera_rays", "irradiance", "traversal", "traversal"]
    assert info[-1].fraction == 1.0
    assert len(keep.records) == 104  # the rest at DEBUG
    assert info[1].fraction == pytest.approx(0.15 * 51 / 100, abs=1e-4)
    assert info[2].fraction == pytest.approx(0.15 + 0.35 * 0.5)


# ---------------------------------------------------------------------------------------------- OpenJD


def test_farm_task_prints_openjd_progress_and_status_in_an_openjd_session(
        shot, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    stage, _ = shot
    settings = json.dumps({"resolution": "32x24", "camera": "/World/Camera", "spacing": 0.1, "threads": 1})
    common = ["--stage", stage, "--frame", "1", "--tiles", "1x1", "--out-dir", str(tmp_path / "out"),
              "--settings", settings]
    assert farm_task.main(["bake", *common]) == 0  # outside a session: log lines, no OpenJD lines
    out = capsys.readouterr().out.splitlines()
    assert not any(OPENJD.match(line) for line in out)
    assert any(LINE.match(line) and "lighting" in line for line in out)

    monkeypatch.setenv(log.OPENJD_ENV, str(tmp_path))  # what the OpenJD session runtime sets
    for kind in (["bake"], ["evaluate", "--tile", "0"]):
        assert farm_task.main([*kind, *common]) == 0
        out = capsys.readouterr().out.splitlines()
        messages = [OPENJD.match(line).groups() for line in out if OPENJD.match(line)]
        progress = [float(value) for k, value in messages if k == "progress"]
        assert len(progress) >= 3 and progress == sorted(progress) and len(set(progress)) == len(progress)
        assert 0.0 <= progress[0] and progress[-1] == 100.0
        status = [value for k, value in messages if k == "status"]
        assert status[0] == f"{kind[0]} starting" and "frame 1" in status[-1]
        assert any(LINE.match(line) and "starting on" in line and "1 thread" in line for line in out)
    record = json.loads((tmp_path / "out" / "stats" / "0001" / "tile.0.stats.json").read_text())
    assert record["settings"]["threads"] == 1  # threads in --settings reached the integrator


def test_farm_task_error_in_an_openjd_session_prints_openjd_fail(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv(log.OPENJD_ENV, str(tmp_path))
    code = farm_task.main(["evaluate", "--stage", str(tmp_path / "none.usda"), "--frame", "1", "--tiles", "1x1",
                           "--tile", "0", "--out-dir", str(tmp_path / "out"), "--log-format", "json"])
    assert code == 4
    captured = capsys.readouterr()
    assert captured.err.count("\n") == 1 and "error" in captured.err
    lines = captured.out.splitlines()
    assert any(line.startswith("openjd_fail: ") and "does not exist" in line for line in lines)
    assert any(json.loads(line)["phase"] == "start" for line in lines if line.startswith("{"))


# ---------------------------------------------------------------------------------------------- threads


def test_threads_reach_the_integrator_and_the_stats(shot, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert _evaluate(shot, tmp_path, "-q", threads=["--threads", "1"]) == 0
    record = json.loads((tmp_path / "tile.0.stats.json").read_text())
    assert record["settings"]["threads"] == 1
    assert os.environ[THREADS_ENV] == "1" and all(os.environ[name] == "1" for name in BLAS_ENV)
    stage, _ = shot
    assert cli_main(["-q", "bake", stage, "--frame", "1", "--out", str(tmp_path / "c"), *VIEW, "--spacing", "0.2",
                     "--threads", "1", "--quiet"]) == 0
    assert json.loads((tmp_path / "c" / "bake.stats.json").read_text())["settings"]["threads"] == 1
    # "0 threads" in the library is the count --threads set, not every core of the machine
    import numpy as np

    from pointsss.cloud import PointCloud
    from pointsss.integrator import Integrator
    from pointsss.lighting.rays import available_threads
    from pointsss.profiles import Dipole

    monkeypatch.setenv(THREADS_ENV, "3")
    pts = np.random.default_rng(0).random((64, 3))
    nrm = np.tile([0.0, 0.0, 1.0], (64, 1))
    cloud = PointCloud(pts, nrm, np.full(64, 0.01), np.ones((64, 3)))
    skin = Dipole((0.032, 0.17, 0.48), (0.74, 0.88, 1.01), 1.3)
    assert Integrator(cloud, skin, threads=0).threads == 3 == available_threads()
    assert Integrator(cloud, skin, threads=2).threads == 2


def test_threads_options_and_help(capsys: pytest.CaptureFixture[str]) -> None:
    from pointsss.cli.main import build_parser

    for command in ("render", "bake", "evaluate", "study"):
        parser = build_parser([command])
        sub = parser._subparsers._group_actions[0].choices[command]  # noqa: SLF001
        threads = next(a for a in sub._actions if "--threads" in a.option_strings)  # noqa: SLF001
        assert "integrator" in threads.help and "BLAS" in threads.help, command
    serve = build_parser(["serve"])._subparsers._group_actions[0].choices["serve"]  # noqa: SLF001
    threads = next(a for a in serve._actions if "--threads" in a.option_strings)  # noqa: SLF001
    assert "concurrent calls" in threads.help
    assert cli_main(["evaluate", "s.usda", "--frame", "1", "--cloud", "c", "--tile", "0", "--out", "t.exr",
                     "--threads", "5000"]) == 2
    assert "--threads" in capsys.readouterr().err
    assert cli_main(["render", "s.usda", "--frames", "1", "--out", "o", "--threads", "2", "--bake-service", "h:1",
                     "--workers", "h:2"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--threads" in err and "--workers" in err


def test_allotted_cpus_follows_the_affinity_of_a_child_process(tmp_path: Path) -> None:
    code = ("import os; cpu = min(os.sched_getaffinity(0)); os.sched_setaffinity(0, {cpu});"
            "from pointsss.resources import allotted_cpus, thread_count;"
            "from pointsss.shot.render import render_resources;"
            "print(allotted_cpus(), thread_count(), *render_resources())")
    env = {k: v for k, v in os.environ.items() if k != THREADS_ENV}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["1", "1", "1", "1"]  # one CPU: one thread, one worker of one thread
    assert allotted_cpus() <= len(os.sched_getaffinity(0))
    assert thread_count(0) == allotted_cpus() and thread_count(7) == 7


def test_cgroup_cpu_quota_v2_and_v1(tmp_path: Path) -> None:
    v2 = tmp_path / "v2"
    (v2 / "farm" / "task7").mkdir(parents=True)
    (v2 / "farm" / "task7" / "cpu.max").write_text("150000 100000\n")
    assert cgroup_cpu_quota("0::/farm/task7\n", v2) == pytest.approx(1.5)
    (v2 / "farm" / "cpu.max").write_text("100000 100000\n")  # a tighter limit on the parent wins
    assert cgroup_cpu_quota("0::/farm/task7\n", v2) == pytest.approx(1.0)
    (v2 / "farm" / "cpu.max").write_text("max 100000\n")
    (v2 / "farm" / "task7" / "cpu.max").write_text("max 100000\n")
    assert cgroup_cpu_quota("0::/farm/task7\n", v2) is None
    (v2 / "cpu.max").write_text("400000 100000\n")  # inside a container: the host's path is not mounted
    assert cgroup_cpu_quota("0::/elsewhere/job\n", v2) == pytest.approx(4.0)

    v1 = tmp_path / "v1"
    (v1 / "cpu,cpuacct" / "job").mkdir(parents=True)
    (v1 / "cpu,cpuacct" / "job" / "cpu.cfs_quota_us").write_text("200000\n")
    (v1 / "cpu,cpuacct" / "job" / "cpu.cfs_period_us").write_text("100000\n")
    text = "4:memory:/job\n3:cpu,cpuacct:/job\n0::/\n"
    assert cgroup_cpu_quota(text, v1) == pytest.approx(2.0)
    (v1 / "cpu,cpuacct" / "job" / "cpu.cfs_quota_us").write_text("-1\n")
    assert cgroup_cpu_quota(text, v1) is None
    assert cgroup_cpu_quota("", v1) is None


def test_render_splits_the_allotted_cpus_between_jobs(monkeypatch: pytest.MonkeyPatch) -> None:
    from pointsss.shot.render import render_resources

    cpus = allotted_cpus()
    assert render_resources() == (cpus, 1)
    assert render_resources(1) == (1, cpus)
    assert render_resources(2, 3) == (2, 3)
    start = time.perf_counter()
    for _ in range(1000):
        allotted_cpus()
    assert time.perf_counter() - start < 1.0  # cheap enough for every "0 threads"


def test_a_render_says_it_is_alive_while_no_task_finishes(shot, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    import importlib

    render_module = importlib.import_module("pointsss.shot.render")  # the module, not the function

    stage, _ = shot
    monkeypatch.setattr(render_module, "HEARTBEAT_S", 0.05)  # the workers' start-up alone takes longer
    heard: list[tuple[str, int, int]] = []
    render_module.render(stage, "1", tmp_path / "r", tiles=(1, 1), jobs=1, threads=1, resolution=(32, 24),
                         camera="/World/Camera", spacing=0.2, progress=lambda *a: heard.append(a))
    assert heard[0] == ("running", 0, 3) and heard[-1] == ("assemble 1", 3, 3)
    log.configure()
    task = log.ProgressLog(log.get("render"), enabled=True)
    task.render("running", 0, 3)
    line = capsys.readouterr().out.strip()
    assert LINE.match(line) and line.endswith("render: running: 0/3 tasks (0%)")
