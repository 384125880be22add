"""``fallmace <command> [flags]``: every entry point of the project behind one command (``python -m fallmace`` too).

Each command's ``--help`` lists its flags, from its config's field docstrings.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "train": ("fallmace.apps.train", "train the MACE policy on a robot's abstract model (the paper; --preset quick)"),
    "eval": ("fallmace.apps.eval", "evaluate a run of any kind (--full-body: in MJX; --controllers picks them)"),
    "finetune": ("fallmace.apps.finetune", "fine-tune a MACE run's policy on full-body MJX falls"),
    "ppo": ("fallmace.apps.train_ppo", "train a joint-space policy with PPO on full-body MJX falls"),
    "reflex": ("fallmace.reflex.training", "search a per-stance fall reflex by the cross-entropy method in MJX"),
    "merge-reflex": ("fallmace.reflex.merge", "assemble one reflex from several reflex runs, stance by stance"),
    "filmstrips": ("fallmace.evaluation.full_body_report", "render the filmstrips of an earlier full-body evaluation"),
    "deploy-sim": ("fallmace.apps.deploy_sim", "run an exported policy as a robot does, in CPU MuJoCo, beside MJX"),
    "export-onnx": ("fallmace.apps.export_onnx", "export a joint-space policy to ONNX (the [onnx] extra)"),
}
"""command: (module whose ``cli(args)`` runs it, one line of help)."""


def usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: fallmace <command> [flags]   (fallmace <command> --help: its flags)", "", "commands:"]
    lines += [f"  {name:{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv=None) -> None:
    """Run the command that ``argv`` (default: the process's arguments) names."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage())
        return
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        raise SystemExit(f"fallmace: unknown command {name!r}\n\n{usage()}")
    importlib.import_module(COMMANDS[name][0]).cli(rest)
