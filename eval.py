"""Evaluate a run: ``python eval.py RUN_DIR [--full-body] [--sweep]`` (``--help`` lists every setting).

The same as ``fallmace eval`` (``fallmace.apps.eval``); ``fallmace --help`` lists every command.
"""

from fallmace.apps.eval import cli, main, parse_cli  # noqa: F401  (main and parse_cli: for tests and scripts)

if __name__ == "__main__":
    cli()
