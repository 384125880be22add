"""Evaluate a trained run: ``python eval.py RUN_DIR [--full-body] [--sweep]`` (``--help`` lists every setting).

The work is ``fallmace.apps.eval``; outside a checkout run ``fallmace-eval`` or ``python -m fallmace.apps.eval``.
"""

from fallmace.apps.eval import cli, main, parse_cli  # noqa: F401  (main and parse_cli: for tests and scripts)

if __name__ == "__main__":
    cli()
