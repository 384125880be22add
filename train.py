"""Train the safe-falling policy: ``python train.py [--preset quick] [--help]`` (the papers' settings by default).

The same as ``fallmace train`` (``fallmace.apps.train``); ``fallmace --help`` lists every command.
"""

from fallmace.apps.train import cli, main, parse_cli  # noqa: F401  (main and parse_cli: for tests and scripts)
from fallmace.config import TrainConfig  # noqa: F401

if __name__ == "__main__":
    cli()
