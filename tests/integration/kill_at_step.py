"""A Lightning callback for the interruption tests: the run SIGKILLs itself when training step `step` + 1 starts,
so every checkpoint of steps up to `step` is on disk and none after it (a deterministic kill, no polling).
Not a test module: train.py subprocesses load it by `+callbacks.kill._target_=kill_at_step.KillAtStep` with
tests/integration/ on their PYTHONPATH."""

from __future__ import annotations

import os
import signal

import lightning as L


class KillAtStep(L.Callback):
    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch, batch_idx: int) -> None:
        if trainer.global_step == self.step:  # step `step` and its checkpoints are done
            os.kill(os.getpid(), signal.SIGKILL)
