"""The ``abot-edge`` entry point: one parser, each command group's
sub-commands registered by its module. Only this package prints."""

from __future__ import annotations

import argparse
import logging
import sys

from abot_edge.errors import AbotEdgeError

from . import evaluate, model, recipe, run, serial, sim, train

COMMAND_GROUPS = (run, model, train, recipe, sim, evaluate, serial)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="abot-edge", description="Streaming ABot-Recon on onnxruntime")
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="cmd", required=True)
    for group in COMMAND_GROUPS:
        group.add_commands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return args.fn(args)
    except AbotEdgeError as e:
        print(f"abot-edge: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        print(f"abot-edge: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
