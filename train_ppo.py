"""Train a joint-space fall policy with Brax's PPO in MJX: ``python train_ppo.py [--preset quick] [--help]``.

The work is ``fallmace.apps.train_ppo``; outside a checkout run ``fallmace-train-ppo``.
"""

from fallmace.apps.train_ppo import cli, main, parse_cli  # noqa: F401  (main and parse_cli: for tests and scripts)

if __name__ == "__main__":
    cli()
