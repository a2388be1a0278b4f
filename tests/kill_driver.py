"""Run the rsadapt CLI (or a script) with the trainer made to crash right after its checkpoint at step N.

    python tests/kill_driver.py N -m ARGS...        # rsadapt ARGS...
    python tests/kill_driver.py N SCRIPT ARGS...    # SCRIPT run as __main__ with ARGS

The trainer is wrapped here, in the test driver, not in production code: ``checkpoint_due`` is made true at
step N, and ``checkpoint`` ends the process with ``os._exit(17)`` (no clean-up, no ``finally``: a crash)
once that checkpoint is written. The resume tests then continue the run and compare it with an
uninterrupted one.
"""
from __future__ import annotations

import os
import runpy
import sys

from rsadapt.train import loop

KILL_EXIT = 17


def arm(step: int) -> None:
    due, checkpoint = loop._Trainer.checkpoint_due, loop._Trainer.checkpoint

    def checkpoint_due(self, end_of_epoch: bool) -> bool:
        return due(self, end_of_epoch) or self.step == step

    def checkpoint_then_die(self) -> None:
        checkpoint(self)
        if self.step == step:
            os._exit(KILL_EXIT)

    loop._Trainer.checkpoint_due = checkpoint_due
    loop._Trainer.checkpoint = checkpoint_then_die


if __name__ == "__main__":
    arm(int(sys.argv[1]))
    if sys.argv[2] == "-m":
        from rsadapt.cli.main import main

        sys.exit(main(sys.argv[3:]))
    sys.argv = sys.argv[2:]
    runpy.run_path(sys.argv[0], run_name="__main__")
