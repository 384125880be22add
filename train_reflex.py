"""Learn a fall reflex per stance in MJX: ``python train_reflex.py [--preset cpu|quick] [--help]``.

The work is ``fallmace.apps.train_reflex``; outside a checkout run ``fallmace-train-reflex``.
"""

from fallmace.apps.train_reflex import cli, main, parse_cli  # noqa: F401  (main and parse_cli: for tests and scripts)

if __name__ == "__main__":
    cli()
