"""The ``p2v`` command.

Each subcommand lives beside the code it drives and exposes ``register(subparsers)``,
which adds its parser and sets ``func`` to a callable taking the parsed arguments.
Heavy imports (torch, open3d, pycolmap) stay inside those callables so that ``p2v --help``
is instant.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# (module, description) in the order `p2v --help` lists them.
COMMANDS = [
    "p2v.synth.command",  # render
    "p2v.data.command",  # voxelize
    "p2v.commands.train",  # train
    "p2v.commands.evaluate",  # eval
    "p2v.commands.check",  # check
    "p2v.commands.reconstruct",  # reconstruct
    "p2v.commands.poses",  # poses
    "p2v.commands.compare",  # compare
    "p2v.commands.demo",  # demo
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="p2v", description="3D object reconstruction from one or more images (Pix2Vox++ and LSM-Ctx-Fusion).")
    parser.add_argument("--debug", action="store_true", help="show the full traceback on errors")
    parser.add_argument("-v", "--verbose", dest="log_verbose", action="store_true", help="show the log of the libraries underneath (COLMAP's), quiet by default")
    parser.add_argument(
        "--threads", type=int, metavar="N", help="torch threads for the network (default: torch's, one per physical core; data loader workers use one each)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:  # that command is not built yet
                continue
            raise
        module.register(sub)
    return parser


FAST_EXIT = ("reconstruct", "poses")
"""One-shot commands the console script ends without the interpreter's teardown (:func:`entry`)."""
_fast_exit = False


def entry() -> None:
    """The ``p2v`` console script and ``python -m p2v``: :func:`main`, then its exit status.

    After :data:`FAST_EXIT` commands (every file they write is closed and renamed into place
    before they return) the process ends with ``os._exit`` once the standard streams and the
    logs are flushed: tearing down an interpreter that has imported torch takes 0.35 s, a
    tenth of a one-photo reconstruction. :func:`main` itself (tests, other Python code) returns.
    """
    rc = main()
    if _fast_exit:
        import logging
        import os

        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    sys.exit(rc)


def main(argv: list[str] | None = None) -> int:
    global _fast_exit
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    _fast_exit = args.command in FAST_EXIT
    from p2v.errors import P2VError, user_message

    if args.log_verbose:
        from calib.colmap import set_colmap_log

        set_colmap_log(True)
    if args.threads is not None:
        if args.threads < 1:
            print(f"p2v: error: --threads must be at least 1, got {args.threads}", file=sys.stderr)
            return 2
        import torch

        torch.set_num_threads(args.threads)
    try:
        result = args.func(args)
    except P2VError as e:
        if args.debug:
            raise
        print(f"p2v {args.command}: error: {user_message(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"p2v {args.command}: interrupted", file=sys.stderr)
        return 130
    except (OSError, ValueError, RuntimeError) as e:
        if args.debug:
            raise
        print(f"p2v {args.command}: error: {user_message(e)} (run with --debug for the traceback)", file=sys.stderr)
        return 1
    return int(result or 0)


if __name__ == "__main__":
    entry()
