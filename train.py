"""Train the safe-falling policy: ``python train.py [--preset quick] [--help]`` (the papers' settings by default).

The work is ``fallmace.apps.train``; outside a checkout run ``fallmace-train`` or ``python -m fallmace.apps.train``.
"""

from fallmace.apps.train import cli, main, parse_cli  # noqa: F401  (main and parse_cli: for tests and scripts)
from fallmace.config import TrainConfig  # noqa: F401

if __name__ == "__main__":
    cli()
