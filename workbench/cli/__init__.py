"""The ``workbench`` command: one module per command family, the shared flags in :mod:`workbench.cli.common`.

Argument parsing imports nothing heavy (``--help`` and ``--version`` are instant); each command
imports what it needs when it runs. A :class:`~workbench.errors.WorkbenchError` becomes a one-line
``error: ...`` on stderr and exit status 2.

| module | commands |
|---|---|
| :mod:`~workbench.cli.machine` | ``machine check`` |
| :mod:`~workbench.cli.simulate` | ``simulate frf``, ``simulate butterfly`` |
| :mod:`~workbench.cli.logs` | ``inspect``, ``view``, ``convert`` |
| :mod:`~workbench.cli.identify` | ``identify`` |
| :mod:`~workbench.cli.pipeline` | ``run``, ``sweep``, ``steps`` |
| :mod:`~workbench.cli.foreign` | ``spectrum``, ``modal``, and the foreign-log paths of ``inspect``, ``view``, ``convert`` |
| :mod:`~workbench.cli.datasets` | ``datasets build``, ``datasets check`` |
"""

from __future__ import annotations

import sys

from workbench import __version__
from workbench.cli import datasets, foreign, identify, logs, machine, pipeline, simulate
from workbench.cli.common import Parser


def build_parser() -> Parser:
    """The ``workbench`` parser: every family's subcommands, in the order ``--help`` lists them."""
    parser = Parser(
        prog="workbench",
        description="feedrate-twin workbench: digital twin of CNC feed drives for feedrate optimization.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    machine.add_parsers(sub)
    simulate.add_parsers(sub)
    logs.add_parsers(sub)
    identify.add_parsers(sub)
    pipeline.add_parsers(sub)
    foreign.add_parsers(sub)
    pipeline.add_steps_parser(sub)
    datasets.add_parsers(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        # a group without its subcommand: show that group's help
        target = {"machine": "machine", "simulate": "simulate", "datasets": "datasets"}.get(args.command or "")
        if target:
            parser.parse_args([target, "--help"])
        parser.print_help()
        return 0
    from workbench.errors import WorkbenchError

    try:
        return func(args) or 0
    except WorkbenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `workbench inspect LOG | head`: stop quietly (before OSError: it is one)
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except OSError as exc:  # a file or folder the user named that the system refuses: one line
        import errno

        if exc.errno not in (errno.EACCES, errno.EPERM, errno.ENOENT, errno.EISDIR, errno.ENOTDIR, errno.ENAMETOOLONG, errno.EROFS, errno.ENOSPC, errno.EEXIST):
            raise
        name = str(exc.filename) if exc.filename is not None else ""
        print(f"error: {name[:120] + '…' if len(name) > 120 else name}: {exc.strerror or exc}", file=sys.stderr)
        return 2
