import os
import subprocess
import sys

import pytest

CHILD = os.path.join(os.path.dirname(__file__), "child.py")


@pytest.fixture
def child():
    """start(*args) -> (process, first line); every process started is killed at the end."""
    procs = []

    def start(*args, timeout=20.0):
        p = subprocess.Popen([sys.executable, CHILD, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
        procs.append(p)
        import select
        ready, _, _ = select.select([p.stdout], [], [], timeout)
        if not ready:
            raise AssertionError(f"child {args} did not start within {timeout} s")
        line = p.stdout.readline()
        if not line.startswith("ready"):
            p.kill()
            raise AssertionError(f"child {args} failed: {line}{p.stderr.read()}")
        return p, line
    yield start
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait()
