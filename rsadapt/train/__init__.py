"""Training: ``run_training(config, out_dir)`` with a schema-checked config (``rsadapt.train.config``),
exact resume, consistency early stop and torchrun data parallelism. See ``rsadapt train --help``."""
from .config import config_hash, resolve_config
from .loop import TrainingDiverged, TrainResult, run_training

__all__ = ["run_training", "TrainResult", "TrainingDiverged", "resolve_config", "config_hash"]
