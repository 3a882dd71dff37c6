"""The `gslog` command: parses arguments, calls one library function per command, maps errors to exit codes."""
from __future__ import annotations

import sys

import click

from gslog.errors import InputError


@click.group()
@click.version_option(package_name="gslog")
def gslog() -> None:
    """Record RGB-D sessions, replay them through 2DGS-SLAM, inspect and diff the runs."""


# --- data in: record / info / recover -------------------------------------------------------


# --- replay: run / export -----------------------------------------------------------------


# --- inspect: diff / view -----------------------------------------------------------------


def main() -> None:
    """Entry point: bad input is one line on stderr and exit code 2, never a traceback."""
    try:
        gslog.main(standalone_mode=False)
    except InputError as e:
        click.echo(f"gslog: error: {e}", err=True)
        sys.exit(2)
    except click.exceptions.Abort:
        click.echo("gslog: interrupted", err=True)
        sys.exit(130)
    except click.ClickException as e:
        e.show()
        sys.exit(e.exit_code)
    except click.exceptions.Exit as e:
        sys.exit(e.exit_code)


if __name__ == "__main__":
    main()
