"""The mutation check itself: every deliberate bug still applies to the current
source, and one of them, run for real, is caught by its tests."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

from script_module import load_script

HERE = Path(__file__).resolve().parent


def _load():
    return load_script(HERE / "mutation_check.py", "mutation_check")


def test_every_mutation_applies_once_to_the_installed_source():
    mc = _load()
    names = [m.name for m in mc.MUTATIONS]
    assert len(names) == len(set(names))
    for m in mc.MUTATIONS:
        spec = importlib.util.find_spec(m.module)
        assert spec is not None and spec.origin, m.module
        source = Path(spec.origin).read_text()
        assert source.count(m.find) == 1, f"{m.name}: its text is not once in {m.module}"
        for t in m.tests:
            assert (HERE.parent / t.split("::")[0]).is_file(), t


@pytest.mark.slow
def test_a_mutation_run_for_real_is_caught_and_a_stale_one_is_not_applied():
    mc = _load()
    (m,) = [m for m in mc.MUTATIONS if m.name == "overlap-off-by-one"]
    caught = mc.run_one(m, ("tests/test_assemble_boundaries.py",), sys.executable, 600)
    assert caught.applied and caught.caught and caught.failed_tests
    stale = mc.Mutation("stale", m.module, "this text is in no module", "", m.tests)
    missed = mc.run_one(stale, ("tests/test_assemble_boundaries.py",), sys.executable, 600)
    assert not missed.applied and not missed.caught
