"""The ``bpicert`` command line.

Subcommands live in their own modules and are imported only when invoked (or when
``--help`` lists them), so ``bpicert --help`` stays well under a second: command modules
import click only at top level and pull numpy/scipy/cvxpy/pandas inside the command body.
Every :class:`~bpicert.shared.errors.BpicertError` is printed as one line (no traceback)
and exits 2.
"""

from __future__ import annotations

import importlib
import sys

import click

__all__ = ["main", "cli"]

# name -> ("module:attribute", one-line help shown by `bpicert --help`)
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": (
        "bpicert.services.cli.simulate:simulate",
        "Simulate one trajectory (LFM or HFM) to Parquet.",
    ),
    "models": (
        "bpicert.services.cli.models:models",
        "Plant-model experiments (E1: bilinear vs nonlinear).",
    ),
    "lmi": (
        "bpicert.services.cli.lmi:lmi",
        "LMI stability certificates (paper Table 2 and beyond).",
    ),
    "report": (
        "bpicert.services.cli.report:report",
        "Summarise a certificate: tables, PNG maps, summary.md.",
    ),
    "verify": (
        "bpicert.services.cli.report:verify",
        "Check a certificate; compare it with a baseline (CI gate).",
    ),
    "run": ("bpicert.services.cli.cluster:run", "Run a job on an embedded local cluster."),
    "submit": ("bpicert.services.cli.cluster:submit", "Submit a job to a running coordinator."),
    "status": ("bpicert.services.cli.cluster:status", "Show job status."),
    "cancel": ("bpicert.services.cli.cluster:cancel", "Cancel a job."),
    "router": ("bpicert.services.cli.cluster:router", "Run a Zenoh router."),
    "coordinator": ("bpicert.services.cli.cluster:coordinator", "Run the coordinator daemon."),
    "worker": ("bpicert.services.cli.cluster:worker", "Run worker processes."),
    "aggregator": ("bpicert.services.cli.cluster:aggregator", "Run the aggregator daemon."),
    "dashboard": (
        "bpicert.services.cli.dashboard:dashboard",
        "Serve a read-only web view of a running cluster.",
    ),
}

#: commands the embedded cluster starts and nobody types: not listed in the help
HIDDEN = {"pool": ("bpicert.services.cli.cluster:pool", "The embedded cluster's compute pool.")}


class _LazyGroup(click.Group):
    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(COMMANDS)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        entry = COMMANDS.get(cmd_name) or HIDDEN.get(cmd_name)
        if entry is None:
            return None
        target, short = entry
        module, attr = target.split(":")
        mod = importlib.import_module(module)
        cmd: click.Command = getattr(mod, attr)
        if cmd.short_help is None:
            cmd.short_help = short
        return cmd


@click.group(cls=_LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="bpicert")
def cli() -> None:
    """bpicert — Monte Carlo and LMI certification of drilling attitude controllers."""


def _one_line(text: str) -> str:
    return " ".join(text.split())


def main(argv: list[str] | None = None) -> int:
    """Console-script entry point: run the CLI; every error is one line on stderr.

    Bad input (a BpicertError, a click usage error, an unusable path) exits 2; an error
    nobody anticipated is a bug and exits 1 with its type and message (set
    ``BPICERT_TRACEBACK=1`` to see the traceback as well).
    """
    import os

    from bpicert.shared.errors import BpicertError, SpecErrors

    try:
        rv = cli.main(args=argv, prog_name="bpicert", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        return 130
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except click.UsageError as exc:
        where = exc.ctx.command_path if exc.ctx is not None else "bpicert"
        click.echo(
            f"error: {_one_line(exc.format_message())} (see '{where} --help')", err=True
        )
        return 2
    except click.ClickException as exc:
        click.echo(f"error: {_one_line(exc.format_message())}", err=True)
        return exc.exit_code if exc.exit_code else 2
    except SpecErrors as exc:
        for err in exc.errors:
            click.echo(f"error: {err}", err=True)
        return 2
    except BpicertError as exc:
        click.echo(f"error: {_one_line(str(exc))}", err=True)
        return 2
    except OSError as exc:
        # a path the command could not use; the commands check theirs first, this is the net
        what = f"{exc.filename}: " if exc.filename else ""
        click.echo(f"error: {what}{exc.strerror or exc}", err=True)
        return 2
    except Exception as exc:
        if os.environ.get("BPICERT_TRACEBACK"):
            raise
        click.echo(
            f"error: internal error, a bug in bpicert: {type(exc).__name__}: "
            f"{_one_line(str(exc))[:500]} (BPICERT_TRACEBACK=1 shows where)",
            err=True,
        )
        return 1
    return rv if isinstance(rv, int) else 0


if __name__ == "__main__":
    sys.exit(main())
