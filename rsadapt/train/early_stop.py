"""The early-stop rule: lower is better; stop after more than ``patience`` evaluations without an
improvement larger than ``min_delta`` (patience 0: at the first rise, as in the study)."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

MONITOR = {"consistency": "ce", "val_loss": "val_loss", "none": None}


@dataclass
class EarlyStopState:
    criterion: str
    patience: int = 0
    min_delta: float = 0.0
    best_value: float | None = None
    best_step: int | None = None
    best_epoch: float | None = None
    bad_evaluations: int = 0
    stop: bool = False

    @property
    def monitor(self) -> str | None:
        return MONITOR[self.criterion]

    def update(self, row: dict) -> bool:
        """Take one evaluation row; True when it is the new best (its weights must be kept)."""
        if self.monitor is None:
            return False
        value = row.get(self.monitor)
        if value is None or not math.isfinite(value):
            # a non-finite criterion is never an improvement
            self.bad_evaluations += 1
        elif self.best_value is None or value < self.best_value - self.min_delta:
            self.best_value, self.best_step, self.best_epoch = float(value), row["step"], row["epoch_float"]
            self.bad_evaluations = 0
            return True
        else:
            self.bad_evaluations += 1
        self.stop = self.bad_evaluations > self.patience
        return False

    @property
    def reason(self) -> str:
        return {"ce": "consistency_rise", "val_loss": "val_loss_converged"}.get(self.monitor or "", "")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "EarlyStopState":
        return cls(**data)
