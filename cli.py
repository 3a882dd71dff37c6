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
_DIFF_LIMITS = (
    ("--max-trans", float, "per-frame translation of B from A (m)"),
    ("--max-rot", float, "per-frame rotation of B from A (deg)"),
    ("--max-ate", float, "ATE RMSE of B w.r.t. A (m)"),
    ("--max-ate-gt", float, "ATE RMSE of B w.r.t. ground truth (m)"),
    ("--max-ate-gt-increase", float, "ATE RMSE w.r.t. ground truth, B minus A (m)"),
    ("--max-rpe-trans", float, "RPE RMSE of B w.r.t. A, translation (m)"),
    ("--max-rpe-rot", float, "RPE RMSE of B w.r.t. A, rotation (deg)"),
    ("--max-map-chamfer", float, "chamfer distance of the final splat centres (m)"),
    ("--max-splat-count-diff", int, "splat count difference at a common map sync"),
)
_DIFF_REQUIRE = ("--same-keyframes", "--same-loops", "--same-config", "--identical-streams")


def _diff_options(f):
    for name, kind, text in reversed(_DIFF_LIMITS):
        f = click.option(name, type=kind, default=None, help=f"Tolerance: {text}.")(f)
    for name in reversed(_DIFF_REQUIRE):
        f = click.option(name, is_flag=True, default=None, help=f"Tolerance: require {name[2:].replace('-', ' ')}.")(f)
    return f


@gslog.command()
@click.argument("a", type=click.Path())
@click.argument("b", type=click.Path())
@click.option("--align", type=click.Choice(["se3", "sim3", "none"]), default="se3", show_default=True,
              help="Umeyama alignment for ATE/RPE (evo_ape -a / -as).")
@click.option("--assoc", type=click.Choice(["evo", "tum"]), default="evo", show_default=True,
              help="Stamp association: evo's nearest stamp (0.01 s) or TUM associate.py's greedy one-to-one (0.02 s).")
@click.option("--max-diff", type=float, default=None, help="Association window in seconds (default per --assoc).")
@click.option("--rpe-delta", type=click.IntRange(min=1), default=1, show_default=True, help="RPE step in frames.")
@click.option("--ground-truth", "ground_truth", type=click.Path(), default=None,
              help="Ground truth (TUM file or session) when neither input has one.")
@click.option("--tolerances", "tolerances_file", type=click.Path(), default=None,
              help="YAML file of tolerances (names as the flags, e.g. max_ate: 0.01); flags override it.")
@_diff_options
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
def diff(a, b, align, assoc, max_diff, rpe_delta, ground_truth, tolerances_file, as_json, **limits):
    """Compare B with A (runs, sessions' ground truth, or TUM trajectory files).

    Exit 0 within tolerance, 1 beyond it, 2 on bad input. With no tolerance given, B must
    reproduce A: same poses (to 1e-9), keyframes, loops, config and messages.
    """
    from gslog.diff import Settings, Tolerances, diff_files, format_report, to_json

    tol = Tolerances.from_yaml(tolerances_file) if tolerances_file else Tolerances()
    tol = tol.merged(Tolerances.from_mapping({k: v for k, v in limits.items() if v is not None}, "command line"))
    result = diff_files(a, b, tol, Settings(align=align, assoc=assoc, max_diff=max_diff, rpe_delta=rpe_delta),
                        ground_truth=ground_truth)
    click.echo(to_json(result) if as_json else format_report(result))
    if not result.within_tolerance:
        raise click.exceptions.Exit(1)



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
