"""Shared by the test modules: one smoke recording by the planner expert, made once per session
(`collect_expert.py --preset smoke --expert planner --phases record`, real rendering). A module that
needs a run directory copies it (`recorded_run`) and trains its own stages there, so that no module's
outputs reach another's."""
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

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


@pytest.fixture(scope="session")
def smoke_recording(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("smoke_recording") / "run"
    out = subprocess.run([sys.executable, str(ROOT / "collect_expert.py"), "--preset", "smoke", "--run-dir", str(run),
                          "--expert", "planner", "--phases", "record"], cwd=ROOT, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return run


@pytest.fixture(scope="module")
def recorded_run(smoke_recording, tmp_path_factory) -> Path:
    """A private copy of the shared smoke recording: <tmp>/run with data/ and config_collect_expert.json."""
    run = tmp_path_factory.mktemp("run") / "run"
    shutil.copytree(smoke_recording, run)
    return run
