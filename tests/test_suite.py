"""The suite's own guards: a subprocess that hangs fails its test within the deadline (conftest.py)."""
import subprocess
import sys
import time

import pytest


def test_a_hanging_subprocess_fails_within_the_deadline(monkeypatch):
    import conftest
    monkeypatch.setattr(conftest, "SUBPROCESS_TIMEOUT_S", 1)
    start = time.time()
    with pytest.raises(subprocess.TimeoutExpired):
        subprocess.run([sys.executable, "-c", "import time; time.sleep(30)"], capture_output=True)
    assert time.time() - start < 10
    out = subprocess.run([sys.executable, "-c", "print('ok')"], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "ok"  # a call with its own timeout keeps it
