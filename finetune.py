"""Fine-tune a trained run's policy on full-body falls in MJX: ``python finetune.py RUN_DIR`` (``--help`` lists
every setting).

The work is ``fallmace.apps.finetune``; outside a checkout run ``fallmace-finetune`` or
``python -m fallmace.apps.finetune``.
"""

from fallmace.apps.finetune import cli, main, parse_cli  # noqa: F401  (main and parse_cli: for tests and scripts)

if __name__ == "__main__":
    cli()
