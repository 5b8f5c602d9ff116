"""The ``evtool`` command line: a thin typer layer over library functions.

Commands parse options and call one function; heavy imports (torch, onnx, pycolmap) happen
inside the commands that need them, so ``evtool --help`` and the device commands work without
torch. Errors a user can cause (:class:`runtime.errors.EvtoolError`) end as one line on stderr
and exit code 2, never a traceback.

One module per command group: :mod:`~toolkit.cli.io` (info, voxel, filter, simulate, demo),
:mod:`~toolkit.cli.export` (plan, export), :mod:`~toolkit.cli.train` (pretrain, retrain,
face-mask, eval-recon), :mod:`~toolkit.cli.serve` (serve, triton), :mod:`~toolkit.cli.client`
and :mod:`~toolkit.cli.client_localize` (client), :mod:`~toolkit.cli.eval` (map, calibrate, eval),
:mod:`~toolkit.cli.audit` and :mod:`~toolkit.cli.audit_network` (audit); what they share is in
:mod:`~toolkit.cli.common`.
"""

from __future__ import annotations

import typer

from runtime.errors import EvtoolError

# isort: off
# each registers its commands on the app, in the order --help lists them
from toolkit.cli import io, export, train, serve, client, client_localize, eval, audit, audit_network  # noqa: F401
# isort: on
from toolkit.cli.common import app, tidy_help

__all__ = ["app", "main"]

tidy_help(app)


def main() -> None:
    """Console entry point: user errors become one line and exit code 2."""
    try:
        app()
    except EvtoolError as e:
        typer.echo(f"evtool: error: {e}", err=True)
        raise SystemExit(2) from None
    except OSError as e:  # the machine said no (disk full, permissions, a device): not a bug
        where = f"{e.filename}: " if e.filename else ""
        typer.echo(f"evtool: error: {where}{e.strerror or e}", err=True)
        raise SystemExit(2) from None
    except MemoryError:
        typer.echo("evtool: error: out of memory (the input is larger than this machine holds)",
                   err=True)
        raise SystemExit(2) from None
    except KeyboardInterrupt:
        typer.echo("evtool: interrupted", err=True)
        raise SystemExit(130) from None
