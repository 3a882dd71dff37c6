"""Imported first by every benchmark script (this folder is sys.path[0] when one runs): puts the checkout the
script lives in first on the import path, so a benchmark measures the code beside it and not whichever gslog
is installed (a worktree's benchmark otherwise runs the editable install's code), and takes this folder off
it (benchmarks/slam.py would shadow the slam package)."""
import sys
from pathlib import Path

_HERE = Path(__file__).resolve().parent
sys.path[:] = [str(_HERE.parent)] + [p for p in sys.path if Path(p or ".").resolve() != _HERE]
