"""One reflex from several train_reflex.py runs, each stance from the run best on their shared validation falls:
``python merge_reflex.py --runs RUN RUN [RUN ...] --out DIR [--help]``.

The work is ``fallmace.apps.merge_reflex``; outside a checkout run ``fallmace-merge-reflex``.
"""

from fallmace.apps.merge_reflex import cli, main, parse_cli  # noqa: F401  (main and parse_cli: for tests and scripts)

if __name__ == "__main__":
    cli()
