"""Fine-tune a trained policy on full-body falls in MJX (Algorithm 1 with MJX falls as the simulator).

Reads a run directory written by train.py and writes RUN_DIR/finetune/ (or
--out), itself a run directory that eval.py reads: config.json (the run's),
finetune.json (this command's settings), finetune_metrics.jsonl,
finetune_checkpoint.npz (--resume continues from it), policy.npz (the
fine-tuned policy that did best on the validation falls), finetune_curve.png
and finetune_summary.json. ``eval.py RUN_DIR --full-body`` then reports the
abstract-only and the fine-tuned policy side by side (docs/finetune.md).
"""

from __future__ import annotations

import pathlib
import shutil

from fallmace.config import FinetuneConfig


def output_dir(config: FinetuneConfig) -> pathlib.Path:
    return pathlib.Path(config.out) if config.out else pathlib.Path(config.run_dir) / "finetune"


def main(config: FinetuneConfig) -> dict:
    from fallmace.body.finetune import CHECKPOINT, run_finetune
    from fallmace.experiment import CONFIG_FILE, load_run
    from fallmace.infra.cli import write_config
    from fallmace.infra.runtime import prepare_mjx_process
    from fallmace.infra.storage import DirectoryInUse, claim_directory

    out = output_dir(config)
    if out.resolve() == pathlib.Path(config.run_dir).resolve():
        raise SystemExit("finetune: --out must not be the run directory itself (its policy.npz would be replaced)")
    if config.resume and not (out / CHECKPOINT).exists():
        raise SystemExit(f"--resume: {out} holds no {CHECKPOINT}")
    try:
        lock = claim_directory(out)  # one writer per run directory (docs/training.md), as the other trainers
    except DirectoryInUse as e:
        raise SystemExit(f"finetune: {e}") from None
    try:
        if (out / CHECKPOINT).exists() and not config.resume:
            raise SystemExit(f"{out} already holds a fine-tuning run; pass --resume or another --out")
        prepare_mjx_process()  # before any JAX computation (docs/rl.md, "The CPU deadlock")
        try:
            run = load_run(config.run_dir)
        except ValueError as e:
            raise SystemExit(f"finetune: {e}") from None
        shutil.copyfile(pathlib.Path(config.run_dir) / CONFIG_FILE, out / CONFIG_FILE)
        write_config(config, out / "finetune.json")
        summary = run_finetune(run, config, out)
    finally:
        lock.release()
    print(f"validation falls' mean max impulse: {summary['start_validation_max_impulse']:.3f} N s (abstract-only) -> "
          f"{summary['best_validation_max_impulse']:.3f} N s (fine-tuned, iteration {summary['best_iteration']}); "
          f"tumbles {summary['start_validation_tumbles']:.0%} -> {summary['best_validation_tumbles']:.0%}")
    print(f"fine-tuned run directory: {out}  (evaluate: python eval.py {config.run_dir} --full-body)")
    return summary


def parse_cli(args=None) -> FinetuneConfig:
    """``FinetuneConfig`` from the command line; a bad value exits with one line that names the field."""
    from fallmace.infra.cli import parse_plain

    return parse_plain(FinetuneConfig, args, __doc__, "finetune.py")


def cli() -> None:
    """The ``fallmace-finetune`` console script (same as ``python finetune.py``)."""
    main(parse_cli())


if __name__ == "__main__":
    cli()
