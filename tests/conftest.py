"""Shared test fixtures: where the real third-party data lies, and how to run the CLI."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as cli.py: idle OpenMP threads must not spin
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from slam.repro import apply_env  # noqa: E402

apply_env()  # as cli.py: the reproducibility profile's library code paths, before torch loads

import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _shared_real() -> Path:
    """The real third-party test data: $GSLOG_SHARED_DATA, else ../shared beside the checkout, else /work/shared."""
    for root in (os.environ.get("GSLOG_SHARED_DATA"), REPO.parent / "shared" / "data" / "real",
                 "/work/shared/data/real"):
        if root and Path(root).is_dir():
            return Path(root)
    return REPO.parent / "shared" / "data" / "real"


SHARED_REAL = _shared_real()


@pytest.fixture
def real_data():
    """Path of ../shared/data/real (skips when this checkout has no shared data beside it)."""
    if not SHARED_REAL.is_dir():
        pytest.skip(f"real test data not present at {SHARED_REAL}")
    return SHARED_REAL


def _gslog_argv(args) -> list[str]:
    return [sys.executable, "-m", "cli", *map(str, args)]


def _gslog_env(**extra: str) -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), **extra)


def _default_sigint() -> None:
    """A shell that starts the tests in the background (nohup, ``&``) hands SIG_IGN down, and Python
    keeps an ignored SIGINT ignored: children a test interrupts get the default back."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def run_gslog(*args, timeout=120, **kw) -> subprocess.CompletedProcess:
    """Run the `gslog` command (this checkout's cli.py) and capture its output."""
    return subprocess.run(_gslog_argv(args), cwd=kw.pop("cwd", REPO), env=_gslog_env(),
                          capture_output=True, text=True, timeout=timeout, **kw)


def start_gslog(*args, env: dict[str, str] | None = None, **popen_kw) -> subprocess.Popen:
    """Start the `gslog` command as a child the test can Ctrl-C (SIGINT) or kill."""
    return subprocess.Popen(_gslog_argv(args), cwd=REPO, env=_gslog_env(**(env or {})),
                            preexec_fn=_default_sigint, **popen_kw)


def partial_of(out: Path) -> Path:
    """The one ``NAME.<random>.partial`` file a SIGKILLed command left beside its output ``out``."""
    found = sorted(out.parent.glob(out.name + ".*.partial"))
    assert len(found) == 1, f"expected one partial file of {out.name}, found {found}"
    return found[0]


@dataclass
class CliResult:
    returncode: int
    stdout: str
    stderr: str


@pytest.fixture
def gslog_cli(capsys, monkeypatch):
    """Run ``cli.main()`` in this process (as the console script does) and capture its output."""
    import cli

    def run(*args) -> CliResult:
        capsys.readouterr()
        monkeypatch.setattr(sys, "argv", ["gslog", *map(str, args)])
        code = 0
        try:
            cli.main()
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        out, err = capsys.readouterr()
        return CliResult(code, out, err)

    return run
