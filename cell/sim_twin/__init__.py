"""The PyBullet digital twin: world builder, physics profiles, rendered camera, assets."""
import atexit
import importlib
import os
import sys


def _hide_c_stdout_at_exit():
    # pybullet's C code leaves its build-time banner in a stdio buffer that is flushed at
    # process exit, after our own output (it would break "the last line is JSON").
    try:
        sys.stdout.flush()
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, 1)
    except (OSError, ValueError):
        pass


def quiet_import(name):
    """Import a module whose C code prints a banner on stdout at exit (pybullet)."""
    if name not in sys.modules:
        atexit.register(_hide_c_stdout_at_exit)
    return importlib.import_module(name)
