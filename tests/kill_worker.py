"""A train.py run on conftest.tiny_run's settings that kills itself with SIGKILL at a chosen point (test_runs).

    python kill_worker.py OUT CACHE NAME MODE N [train.py flags ...]

MODE ``step``: killed when the state has reached iteration N (its metrics row and any checkpoint of N written).
MODE ``checkpoint``: killed halfway through writing the checkpoint of iteration N (its temporary file half written).
"""

import os
import signal
import sys

import numpy as np
import scale_jobs

import train
from fallmace.infra import run, storage
from fallmace.learning import learner

out, cache, name, mode, n = sys.argv[1:6]
n = int(n)


def die():
    os.kill(os.getpid(), signal.SIGKILL)


if mode == "step":
    real = learner.make_iteration

    def make(*args, **kwargs):
        step = real(*args, **kwargs)
        return lambda state, key: die() if int(state.iteration) == n else step(state, key)

    learner.make_iteration = make
else:
    real_save = run.save_checkpoint

    def save(path, state, identity, counter, extra=None):
        if int(np.max(np.asarray(state.iteration))) == n:
            storage.atomic_write(path, lambda f: (f.write(b"PK\x03\x04" + bytes(4096)), f.flush(), die()))
        real_save(path, state, identity, counter, extra)

    run.save_checkpoint = save

train.main(train.parse_cli([*scale_jobs.TINY, "--out-dir", out, "--run-name", name, "--cache-dir", cache, *sys.argv[6:]]))
