"""Imported first by every benchmark script (this folder is sys.path[0] when one runs): puts the checkout the
script lives in first on the import path, so a benchmark measures the code beside it and not whichever gslog
is installed (a worktree's benchmark otherwise runs the editable install's code), and
moves this folder to the end of it: benchmarks/slam.py must not shadow the slam package, and a spawned
back-end process, which re-imports the script with the parent's path, must still find this module.
Then it sets up the process as cli.py does, before numpy and torch load: without the portable profile a
benchmark on an AVX-512 machine ran numpy's and torch's AVX-512 paths, and its figures were not a run's."""
import os
import sys
from pathlib import Path

_HERE = Path(__file__).resolve().parent
sys.path[:] = [str(_HERE.parent)] + [p for p in sys.path if Path(p or ".").resolve() != _HERE] + [str(_HERE)]
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as cli.py: idle OpenMP threads must not spin

from slam.repro import apply_env  # noqa: E402

apply_env()
