"""Errors that the CLI turns into a one-line message and exit code 2 (bad input)."""


class InputError(Exception):
    """Bad user input: the message names the file and the problem, in one line."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")
