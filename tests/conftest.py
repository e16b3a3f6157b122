"""Shared by the test modules: one smoke recording by the planner expert, made once per session
(`collect_expert.py --preset smoke --expert planner --phases record`, real rendering). A module that
needs a run directory copies it (`recorded_run`) and trains its own stages there, so that no module's
outputs reach another's."""
import fcntl
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from common.cli import available_cores

ROOT = Path(__file__).resolve().parents[1]
SUBPROCESS_TIMEOUT_S = 1200  # the longest single call, the smoke chain of tests/test_reproduce.py, takes minutes


@pytest.fixture(scope="session", autouse=True)
def subprocess_deadline():
    """Every subprocess.run a test (or a fixture) makes ends within SUBPROCESS_TIMEOUT_S unless it sets its
    own timeout: a deadlocked worker pool fails its test with TimeoutExpired instead of hanging CI."""
    real = subprocess.run

    def run(*args, **kwargs):
        kwargs.setdefault("timeout", SUBPROCESS_TIMEOUT_S)
        return real(*args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(subprocess, "run", run)
        yield


def pytest_xdist_auto_num_workers(config) -> int:
    """`make test` runs `pytest -n auto` (pytest-xdist): one test process per core this process may use."""
    return available_cores()


@pytest.fixture(scope="session")
def smoke_recording(tmp_path_factory) -> Path:
    """Recorded once for the whole run: under pytest-xdist the first worker records it into the directory all
    workers' temporary directories share, behind a file lock, and the others wait for it and read it."""
    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    run, done = shared / "smoke_recording" / "run", shared / "smoke_recording" / "done"
    with open(shared / "smoke_recording.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.is_file():  # a worker that failed half-way leaves no `done`: record again
            shutil.rmtree(run, ignore_errors=True)
            out = subprocess.run([sys.executable, str(ROOT / "collect_expert.py"), "--preset", "smoke", "--run-dir",
                                  str(run), "--expert", "planner", "--phases", "record"], cwd=ROOT,
                                 capture_output=True, text=True, timeout=600)
            assert out.returncode == 0, out.stderr[-3000:]
            done.touch()
    return run


@pytest.fixture(scope="module")
def recorded_run(smoke_recording, tmp_path_factory) -> Path:
    """A private copy of the shared smoke recording: <tmp>/run with data/ and config_collect_expert.json."""
    run = tmp_path_factory.mktemp("run") / "run"
    shutil.copytree(smoke_recording, run)
    return run
