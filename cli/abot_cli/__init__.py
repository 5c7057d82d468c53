"""The ``abot-edge`` command line: a module per command group (``run``,
``model``, ``train``, ``sim``, ``evaluate``, ``serial``) over functions a
Python user can call too (``abot_cli.run.run_stream``, ...)."""

from .main import build_parser, main

__all__ = ["build_parser", "main"]
