"""Errors that the CLI turns into a one-line message and exit code 2 (bad input)."""
from __future__ import annotations

import os
from pathlib import Path


class InputError(Exception):
    """Bad user input: the message names the file and the problem, in one line."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


def read_yaml_file(path: str | os.PathLike, kind: str, missing: str = "no such file"):
    """The YAML document of a user's file (safe_load), or InputError naming the file: ``missing`` when
    it does not exist, "not a YAML ``kind``" when it cannot be read or parsed."""
    import yaml

    path = Path(path)
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(path, missing) from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise InputError(path, f"not a YAML {kind} ({type(e).__name__})") from None
