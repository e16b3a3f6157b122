"""Running a stage script as a user would, for the tests: `python <script> --preset smoke ...` in the
repository root, its output captured. One place for what every module needs, so that each module's
helper is a line naming its script (conftest's deadline bounds any call that gives no timeout)."""
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROGRESS_BAR = re.compile(r"\d+%\||\d(?:it/s|s/it)\]")  # how tqdm draws a bar and its rate


def run_stage(script: str, *argv, preset: str | None = "smoke", timeout: float | None = None) -> subprocess.CompletedProcess:
    """The finished process of `python <ROOT/script> [--preset <preset>] <argv>` (text output captured)."""
    cmd = [sys.executable, str(ROOT / script), *(["--preset", preset] if preset else []), *map(str, argv)]
    kwargs = {"timeout": timeout} if timeout else {}
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, **kwargs)


def stage_ok(script: str, *argv, **kwargs) -> subprocess.CompletedProcess:
    """run_stage that must succeed; a failure shows the end of its stderr. Its output, not a terminal
    here, is a log: a line per phase, no progress-bar updates (tqdm's "40%|████" and "it/s")."""
    out = run_stage(script, *argv, **kwargs)
    assert out.returncode == 0, out.stderr[-3000:]
    assert not PROGRESS_BAR.search(out.stdout + out.stderr), f"{script}: progress-bar updates in a log"
    return out
