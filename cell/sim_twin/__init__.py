"""The PyBullet digital twin: world builder, physics profiles, rendered camera, assets."""
import importlib
import os
import sys


def quiet_import(name):
    """Import a module whose C code prints a banner on stderr at import (pybullet's build
    time): a one-line error must stay one line."""
    if name in sys.modules:
        return sys.modules[name]
    sys.stderr.flush()
    saved = os.dup(2)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 2)
        return importlib.import_module(name)
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)
