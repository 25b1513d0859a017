"""The ``ufg`` command line.

The CLI is one layer on top of the domain packages: each area registers its subcommands from a module of this
package (``server/cli/human.py`` and so on) with a ``register(subparsers)`` function, so the domain packages
(``server.human``, ``server.robots``, ...) import neither the database nor the app. A command's handler gets the
parsed ``argparse.Namespace`` and returns an exit code.

Start-up: :func:`build_parser` imports every command module, so whatever they import at module level every ``ufg``
command pays, ``--help`` included: today numpy, SciPy, MuJoCo, trimesh, SQLAlchemy and the database queries, the
hand and object libraries and the settings (about 1,600 modules). A handler imports inside itself what its command
module does not load at its top: torch for ``ufg learn``, the FastAPI app for ``ufg serve``, ray for ``--engine
ray``, the pipeline, the generator, exports ... Moving all of those to the top loads 139 more modules and made
``ufg --help`` 21 % slower (medians of 5 interleaved runs at load 21-24: 7.8 s against 6.4 s).
``tests/test_lazy_imports.py`` holds every module to that rule; docs/architecture.md lists the slow modules with
their import times. ``tests/test_learn_model.py`` checks that parsing ``ufg learn list`` imports no torch, and
``tests/test_retarget_mapping.py`` that ``server.cli.retarget`` loads no MuJoCo.

A :class:`server.errors.UserError` anywhere becomes ``ufg: error: ...`` on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import sys
from collections.abc import Sequence

from server import __version__
from server.errors import UserError

# Modules that contribute subcommands, in --help order. A module that does not exist yet is skipped; one that
# exists but fails to import is a real error and is not hidden.
COMMAND_MODULES = (
    "server.cli.api",
    "server.cli.human",
    "server.cli.robots",
    "server.cli.retarget",
    "server.cli.objects",
    "server.cli.sim",
    "server.cli.dataset",
    "server.cli.learn",
    "server.cli.db",
)


def one_line(message: str) -> str:
    """``message`` on one line, for ``ufg: error: ...`` (MuJoCo's parser errors, lists of problems span lines).

    Lines are joined with "; " (a plain space after ``:``, ``(`` or ``,``, none before ``)``), blanks squeezed.
    """
    out = ""
    for line in message.splitlines():
        line = " ".join(line.split())
        if not line:
            continue
        if not out or line.startswith(")"):
            out += line
        else:
            out += (" " if out[-1] in ":(,;" else "; ") + line
    return out or "unknown error"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ufg",
        description="UFG Studio: turn human hand motion into functional grasps for many robot hands.",
    )
    parser.add_argument("--version", action="version", version=f"ufg-studio {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        if importlib.util.find_spec(name) is None:
            continue
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler = getattr(args, "func", None)
    if handler is None:
        parser.print_help()
        return 0 if args.command is None else 2
    try:
        return int(handler(args) or 0)
    except UserError as exc:
        print(f"ufg: error: {one_line(str(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ufg: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # `ufg k2j FILE | head`: the reader went away; not an error of ours. Silence the flush at exit.
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115
        return 0

