"""The ``aerialmap`` command line: a typer app whose commands live one per module in
:mod:`aerialmap.commands` (each module defines ``register(app)``). Every command is a thin wrapper over a
library "tool" function; errors of aerialmap are printed as one line, with a non-zero exit and no traceback.

:func:`main` registers only the module of the command it runs (``aerialmap classify`` imports
:mod:`aerialmap.commands.classify`, not the planners, the service or the batch), so start-up pays only for
what the command uses; ``--help``, no command or an unknown name register them all. The module attribute
``app`` is the app with every command.
"""

from __future__ import annotations

import importlib
import logging
import pkgutil
import sys
import warnings

import typer
from pydantic import ValidationError

from . import commands
from .config import format_validation_error
from .errors import AerialmapError

_app = typer.Typer(
    name="aerialmap",
    help="A-priori cost maps for ground vehicles from aerial lidar surveys, and routes over them.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@_app.callback()
def _root(verbose: int = typer.Option(0, "--verbose", "-v", count=True, help="More log output (-vv: debug).")):
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if verbose < 2:
        # laspy logs decoding failures that aerialmap reports itself as one clear error line
        logging.getLogger("laspy").setLevel(logging.CRITICAL)
        # dask's scheduler and workers log every start and stop at INFO through their own handlers
        for name in ("distributed", "distributed.scheduler", "distributed.worker", "distributed.nanny",
                     "distributed.core", "distributed.http.proxy"):
            logging.getLogger(name).setLevel(logging.WARNING)


_registered: set[str] = set()


def _command_modules() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules(commands.__path__) if not m.name.startswith("_"))


def _register(name: str) -> None:
    """Register the commands of :mod:`aerialmap.commands.<name>` (once)."""
    if name in _registered:
        return
    _registered.add(name)
    module = importlib.import_module(f"{commands.__name__}.{name}")
    register = getattr(module, "register", None)
    if register is not None:
        register(_app)


def _register_all() -> None:
    for name in _command_modules():
        _register(name)


def _command_names() -> set[str]:
    names = {c.name or c.callback.__name__.replace("_", "-") for c in _app.registered_commands}
    return names | {g.name for g in _app.registered_groups}


def _register_for(args: list[str]) -> None:
    """Register what running ``args`` needs: the module named like its command (``evaluate-ground`` ->
    ``evaluate_ground``) when it defines that command, else every command (help, usage errors)."""
    cmd = next((a for a in args if not a.startswith("-")), None)
    if cmd is None or any(a in ("--help", "-h") for a in args[:args.index(cmd)]):
        _register_all()
        return
    name = cmd.replace("-", "_")
    if name in _command_modules():
        _register(name)
        if cmd in _command_names():
            return
    _register_all()


def __getattr__(name: str):
    if name == "app":  # the whole app (tests drive it with typer's CliRunner)
        _register_all()
        return _app
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _is_usage_error(err: BaseException) -> bool:
    """A click usage error (bad option, missing argument, unknown command).

    typer >= 0.20 ships its own copy of click whose exceptions are not subclasses of the installed click's,
    so both are recognised, the vendored one by its interface.
    """
    import click

    if isinstance(err, click.ClickException):
        return True
    return any(c.__name__ == "ClickException" for c in type(err).__mro__) and hasattr(err, "show") \
        and isinstance(getattr(err, "exit_code", None), int)


def _showwarning(message, category, filename, lineno, file=None, line=None):
    print(f"warning: {message}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the exit status."""
    from .util import keep_freed_memory

    keep_freed_memory()
    warnings.showwarning = _showwarning
    args = sys.argv[1:] if argv is None else list(argv)
    try:
        _register_for(args)
        rv = _app(args=args, standalone_mode=False)
    except AerialmapError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except (typer.Exit, SystemExit) as ex:
        code = getattr(ex, "exit_code", getattr(ex, "code", 0))
        return int(code or 0)
    except typer.Abort:
        print("aborted", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("interrupted; outputs already complete are kept, partial ones were not written", file=sys.stderr)
        return 130
    except ValidationError as err:  # an option's value checked by a config model
        cmd = next((a for a in args if not a.startswith("-")), "")
        print(f"error: {format_validation_error(err, 'command-line options')} (see 'aerialmap {cmd} --help')",
              file=sys.stderr)
        return 2
    except MemoryError:
        print("error: out of memory; crop the input to the surveyed area or use larger cells (--cell), or run "
              "on a machine with more memory", file=sys.stderr)
        return 1
    except OSError as err:  # the system refused a read or a write the checks before the work could not foresee
        where = f": {err.filename}" if getattr(err, "filename", None) else ""
        print(f"error: {err.strerror or err}{where} (the system refused a read or write; check the path, its "
              f"permissions and the free space)", file=sys.stderr)
        return 1
    except Exception as err:
        if _is_usage_error(err):
            err.show()
            return int(err.exit_code)
        raise
    # outside standalone mode click returns a typer.Exit's code instead of raising it
    return int(rv) if isinstance(rv, int) else 0


def entry() -> None:
    """The console script: :func:`main`, then the process ends without the interpreter's teardown when
    nothing is left running (:func:`exit_now`)."""
    exit_now(main())


def exit_now(code: int) -> None:
    """End the process with ``code`` once the command is done, skipping Python's finalisation: after a
    command that did real work, tearing down the modules and objects (numba's dispatchers, GDAL, the
    arrays) took 0.4-0.6 s of a 6 s ``classify`` (measured: 0.06 s this way). Taken only when it cannot
    lose anything: the outputs are written and renamed by then (every writer is atomic), stdout and stderr
    are flushed and the ``atexit`` handlers run; a thread still running that is not a daemon, a
    multiprocessing child or a Dask client (its cluster closes at exit) gives the usual exit instead."""
    import atexit
    import os
    import threading

    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):  # a closed or broken stream: let the interpreter report it as usual
        sys.exit(code)
    busy = [t for t in threading.enumerate() if t is not threading.main_thread() and t.is_alive() and not t.daemon]
    mp = sys.modules.get("multiprocessing")
    if busy or (mp is not None and mp.active_children()) or "distributed" in sys.modules:
        sys.exit(code)
    atexit._run_exitfuncs()  # logging's flush, temporary files, ...: what a normal exit runs
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):
        pass
    os._exit(code)


if __name__ == "__main__":
    entry()
