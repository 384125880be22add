"""Fine-tune a trained policy on full-body falls in MJX (Algorithm 1 with MJX falls as the simulator).

Reads a run directory written by ``fallmace train`` and writes RUN_DIR/finetune/
(or --out), itself a run directory that ``fallmace eval`` reads: config.json (the
run's), finetune.json (this command's settings), finetune_metrics.jsonl,
finetune_checkpoint.npz (--resume continues from it), policy.npz (the
fine-tuned policy that did best on the validation falls), finetune_curve.png
and finetune_summary.json. ``fallmace eval RUN_DIR --full-body`` then reports the
abstract-only and the fine-tuned policy side by side (docs/finetune.md).
"""

from __future__ import annotations

import pathlib
import shutil

from fallmace.config import FinetuneConfig

PROG = "fallmace finetune"


def output_dir(config: FinetuneConfig) -> pathlib.Path:
    return pathlib.Path(config.out) if config.out else pathlib.Path(config.run_dir) / "finetune"


def main(config: FinetuneConfig) -> dict:
    """Run (or resume) a fine-tuning; returns its summary. Bad input, a refused run directory or checkpoint exits
    with one line."""
    from fallmace.body.finetune import FINETUNE_RUN, run_finetune
    from fallmace.experiment import CONFIG_FILE, load_run
    from fallmace.infra.run import run_command
    from fallmace.infra.runtime import prepare_mjx_process

    out = output_dir(config)
    if out.resolve() == pathlib.Path(config.run_dir).resolve():
        raise SystemExit(f"{PROG}: --out must not be the run directory itself (its policy.npz would be replaced)")

    def work(run):
        prepare_mjx_process()  # before any JAX computation (docs/rl.md, "The CPU deadlock")
        trained = load_run(config.run_dir)
        shutil.copyfile(pathlib.Path(config.run_dir) / CONFIG_FILE, out / CONFIG_FILE)
        return run_finetune(trained, config, run)

    summary = run_command(FINETUNE_RUN, config, out, work, PROG)
    print(f"validation falls' mean max impulse: {summary['start_validation_max_impulse']:.3f} N s (abstract-only) -> "
          f"{summary['best_validation_max_impulse']:.3f} N s (fine-tuned, iteration {summary['best_iteration']}); "
          f"tumbles {summary['start_validation_tumbles']:.0%} -> {summary['best_validation_tumbles']:.0%}")
    print(f"fine-tuned run directory: {out}  (evaluate: fallmace eval {config.run_dir} --full-body)")
    return summary


def parse_cli(args=None) -> FinetuneConfig:
    """``FinetuneConfig`` from the command line; a bad value exits with one line that names the field. With
    ``--resume``, the output directory's own settings, with the flags a resume may change."""
    from fallmace.body.finetune import FINETUNE_RUN
    from fallmace.infra.run import parse_run_config

    return parse_run_config(FINETUNE_RUN, args, PROG, __doc__, resume_dir=output_dir)


def cli(args=None) -> None:
    """``fallmace finetune``."""
    main(parse_cli(args))
