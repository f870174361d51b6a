"""Names of folders, files and key expressions, in one place."""
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
POLICIES = ROOT / "policies"
RECORDINGS = ROOT / "recordings"
RUNS = ROOT / "runs"                       # training runs (ignored by git; full checkpoints)
OUT = ROOT / "out"                         # renders and reports of ad-hoc runs
DOCS = ROOT / "docs"
DEFAULT_TELEPORT_POLICY = POLICIES / "bridge-teleport"
DEFAULT_POLICY = POLICIES / "bridge-xarm7"
KEY_PREFIX = "cell"
