"""The one host loop of every trainer (``TrainLoop``): it drives a trainer's jitted step, appends each iteration's
row, checkpoints, handles Ctrl-C and shows the progress bar; only it crosses back to Python (``infra.run`` keeps the
run directory it writes into)."""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable


class DeferredInterrupt:
    """While installed (from construction to ``restore``), a first Ctrl-C (SIGINT) only sets ``requested``: the loop
    finishes the iteration, logs its row, checkpoints and stops there, so the checkpoint and ``metrics.jsonl`` agree. A
    second Ctrl-C interrupts at once. Where SIGINT has another handler, or is ignored, or off the main thread (where
    signals cannot be handled), it does nothing."""

    def __init__(self):
        self.requested = False
        self._old = None
        main = threading.current_thread() is threading.main_thread()
        if main and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            self._old = signal.signal(signal.SIGINT, self._handle)

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def restore(self) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
            self._old = None


class TrainLoop:
    """The host loop of every trainer: iterations ``done`` .. ``total`` - 1 of a step ``(state, i) -> (state, row)``
    in the run directory ``run`` (an ``infra.run.RunDirectory``).

    After each step its row (with ``"iteration": i + 1``) is appended to ``metrics.jsonl``, ``on_row(row)`` is
    called (Brax's ``progress_fn``) and the bar advances; every ``checkpoint_every`` iterations and at the end the
    state is checkpointed with ``extra()`` and the training time so far (``train_s``, summed over resumes). A step
    that returns row None was cut short (``stop_requested`` said so inside it): its state is checkpointed at ``i``
    and the loop stops. A first Ctrl-C ends the iteration in flight, checkpoints and raises ``KeyboardInterrupt``."""

    def __init__(self, run, total: int, done: int = 0, checkpoint_every: int = 1, progress: bool = True,
                 desc: str = "train", prior_s: float = 0.0, log=print):
        self.run, self.total, self.done, self.every = run, total, done, max(1, checkpoint_every)
        self.progress, self.desc, self.prior_s, self.log = progress, desc, prior_s, log
        self._interrupt = None
        self._t0 = None

    @property
    def train_s(self) -> float:
        """The training time so far (s), over every resume."""
        return self.prior_s + (time.perf_counter() - self._t0 if self._t0 is not None else 0.0)

    def stop_requested(self) -> bool:
        """Whether a Ctrl-C has asked the loop to stop (a long step may end early on it)."""
        return bool(self._interrupt is not None and self._interrupt.requested)

    def run_steps(self, state, step: Callable, extra: Callable[[], dict] = dict, on_row: Callable | None = None,
                  postfix: Callable[[dict], dict] | None = None):
        """Run the loop from ``state``; returns the state reached (``self.done`` its iteration)."""
        run = self.run
        saved, dirty = self.done, False

        def checkpoint():
            nonlocal saved, dirty
            if dirty or self.done != saved:
                run.save(state, self.done, extra() | {"train_s": self.train_s})
            saved, dirty = self.done, False

        bar = None
        if self.progress and run.writer:
            from tqdm import tqdm

            bar = tqdm(total=self.total, initial=self.done, desc=self.desc, unit="it", dynamic_ncols=True)
        self._t0 = time.perf_counter()
        self._interrupt = DeferredInterrupt()
        try:
            while self.done < self.total:
                i = self.done
                new, row = step(state, i)
                state, dirty = new, True
                if row is None:  # cut short by a stop request: checkpointed where it stands
                    raise KeyboardInterrupt
                row = {"iteration": i + 1, **row}
                run.append_metrics(row)
                self.done = i + 1
                if on_row is not None:
                    on_row(row)
                if bar is not None:
                    bar.update(1)
                    if postfix is not None:
                        bar.set_postfix(postfix(row))
                if self.done % self.every == 0:
                    checkpoint()
                if self._interrupt.requested:
                    raise KeyboardInterrupt
        except KeyboardInterrupt:
            try:  # the state of the last step, unless a second Ctrl-C came while a step consumed it
                checkpoint()
                self.log(f"\ninterrupted: checkpoint at iteration {self.done} in {run.path / run.spec.checkpoint}; "
                         f"continue with {run.spec.command} --resume {run.path}")
            except RuntimeError:
                self.log(f"\ninterrupted mid-iteration: {run.spec.command} --resume {run.path} continues from the last "
                         f"checkpoint")
            raise
        finally:
            self._interrupt.restore()
            if bar is not None:
                bar.close()
        checkpoint()
        self.prior_s, self._t0 = self.train_s, None
        return state
