"""Shared test fixtures: the real third-party data, the CLI run in this process, the tiny session and run.
Helpers that are not fixtures are in helpers.py."""
from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as cli.py: idle OpenMP threads must not spin
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from slam.repro import apply_env  # noqa: E402

apply_env()  # as cli.py: the reproducibility profile's library code paths, before torch loads

import pytest  # noqa: E402
from helpers import IN_PROCESS, SHARED_REAL, TINY, TINY_FRAMES, TINY_HEIGHT, TINY_WIDTH  # noqa: E402


@pytest.fixture
def real_data():
    """Path of ../shared/data/real (skips when this checkout has no shared data beside it)."""
    if not SHARED_REAL.is_dir():
        pytest.skip(f"real test data not present at {SHARED_REAL}")
    return SHARED_REAL


@pytest.fixture(scope="session")
def tiny_session(tmp_path_factory) -> Path:
    """A synthetic session of TINY_FRAMES frames at TINY_WIDTH x TINY_HEIGHT, recorded once per test run."""
    from converters.record import record
    from converters.synthetic import SyntheticOptions

    path = tmp_path_factory.mktemp("tiny") / "s.mcap"
    record("synthetic", path, options=SyntheticOptions(frames=TINY_FRAMES, width=TINY_WIDTH, height=TINY_HEIGHT),
           progress=False)
    return path


@pytest.fixture(scope="session")
def tiny_run(tiny_session):
    """(run file, RunResult) of tiny_session under the TINY config, back-end in process; made once."""
    from gslog.replay import run

    out = tiny_session.with_name("run.mcap")
    return out, run(tiny_session, out, overrides=[*TINY, IN_PROCESS], progress=False)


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
