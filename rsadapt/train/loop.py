"""The training loop: seeded, resumable bit for bit, data-parallel under torchrun, with the consistency
early stop. :func:`run_training` is the one entry point (the CLI and the study call it)."""
from __future__ import annotations

import contextlib
import json
import math
import random
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from ..errors import RsadaptError
from ..resolver import check_device
from ..utils import atomic_write_text
from . import builders
from .checkpoint import checkpoint_paths, list_checkpoints, load_checkpoint, save_checkpoint, save_weights
from .config import config_hash, resolve_config
from .data import EpochOrder, SeededSamples, epoch_loader, train_transform_factory
from ..parallel import DistContext, setup_distributed
from .early_stop import EarlyStopState
from .logs import plot_curves, write_metrics
from .validation import validate



class TrainingDiverged(RsadaptError):
    """The loss became NaN/inf; the run stopped and the last good checkpoint was kept."""


@dataclass
class TrainResult:
    run_dir: Path
    best_path: Path | None
    final_dir: Path | None
    history: list[dict[str, Any]] = field(default_factory=list)
    stop_epoch: int = 0
    stop_reason: str = ""
    steps: int = 0
    best_step: int | None = None


class _LossModule(torch.nn.Module):
    """model + loss as one module, so every forward pass a loss needs (both views for the unsupervised
    ones) runs inside one DistributedDataParallel forward followed by one backward."""

    def __init__(self, model: torch.nn.Module, loss_fn: Callable) -> None:
        super().__init__()
        self.model = model
        self.loss_fn = loss_fn

    def forward(self, batch: dict[str, Any]) -> torch.Tensor:
        return self.loss_fn(self.model, batch).total


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _prepare_run_dir(run_dir: Path, resolved: dict, *, resume: bool, ctx: DistContext) -> None:
    config_path = run_dir / "config.json"
    if resume:
        if not config_path.exists():
            raise RsadaptError(f"{run_dir}: no config.json to resume (start the run without --resume)")
        from .config import load_config_file

        saved = load_config_file(config_path)
        try:
            # resolved again: a config saved before a key was added compares with that key's default
            saved = resolve_config(saved)
            saved_hash = config_hash(saved)
        except (TypeError, ValueError):  # NaN / Infinity in a hand-edited file
            raise RsadaptError(f"{config_path}: the saved config holds a non-finite number; it cannot be "
                               f"the config of this run") from None
        if saved_hash != config_hash(resolved):
            changed = sorted(k for k in set(saved) | set(resolved) if saved.get(k) != resolved.get(k))
            raise RsadaptError(f"{config_path}: --resume with a different config (changed: {', '.join(changed)})")
    elif list_checkpoints(run_dir):
        raise RsadaptError(f"{run_dir}: already holds a run; pass --resume to continue it or choose another --out")
    if ctx.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(config_path, json.dumps(resolved, indent=2) + "\n")
    ctx.barrier()


def _progress(total: int, initial: int, desc: str, disable: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="step", dynamic_ncols=True, leave=False,
                disable=disable)


def run_training(config: dict, out_dir, *, resume: bool = False, quiet: bool = False, model=None,
                 train_set=None, val_set=None, loss_fn=None, ce_fn=None) -> TrainResult:
    """Train per ``config`` (a user or resolved config) into ``out_dir``.

    ``model`` / ``train_set`` / ``val_set`` / ``loss_fn`` / ``ce_fn`` replace what the config would
    build (Python callers with their own objects; the config's names are then only recorded). ``model``
    may also be a callable returning the model, called where the trainer would build it (after seeding:
    a network built there draws the random numbers the trainer's own build would).
    """
    resolved = resolve_config(config)
    run_dir = Path(out_dir)
    device = check_device(resolved["device"], key="device", allow_auto=True)
    ctx = setup_distributed(device)
    if ctx.enabled and device.type == "cuda":
        device = torch.device("cuda", ctx.local_rank)
    created_dir = not run_dir.exists()
    fresh_config = not (run_dir / "config.json").exists()
    prepared = False
    try:
        _prepare_run_dir(run_dir, resolved, resume=resume, ctx=ctx)
        prepared = True
        return _Trainer(resolved, run_dir, ctx, device, quiet=quiet or resolved["log"]["quiet"], model=model,
                        train_set=train_set, val_set=val_set, loss_fn=loss_fn, ce_fn=ce_fn).run(resume)
    except Exception:
        if prepared and not resume and fresh_config and ctx.is_main:
            _undo_fresh_run_dir(run_dir, created_dir)
        raise
    finally:
        ctx.close()


def _undo_fresh_run_dir(run_dir: Path, created_dir: bool) -> None:
    """A new run that failed before its first checkpoint leaves no config.json behind (nor the folder
    when this run created it and nothing else is in it)."""
    if list_checkpoints(run_dir):
        return
    (run_dir / "config.json").unlink(missing_ok=True)
    if created_dir:
        try:
            run_dir.rmdir()
        except OSError:
            pass


class _Trainer:
    def __init__(self, cfg: dict, run_dir: Path, ctx: DistContext, device: torch.device, *, quiet: bool,
                 model, train_set, val_set, loss_fn, ce_fn) -> None:
        self.cfg, self.run_dir, self.ctx, self.device = cfg, run_dir, ctx, device
        self.quiet = quiet
        self.interactive = not quiet and ctx.is_main and sys.stderr.isatty()
        seed_everything(cfg["seed"])
        if train_set is None:
            train_set, default_val = builders.build_datasets(cfg)
            val_set = val_set if val_set is not None else default_val
        self.train_set = train_set
        self.val_set = val_set if val_set is not None else train_set
        if model is None:
            model = builders.build_model(cfg, train_set, quiet=not self.interactive)
        elif not isinstance(model, torch.nn.Module):
            model = model()
        self.model = model.to(device)
        self.loss_fn = loss_fn if loss_fn is not None else builders.build_loss_fn(cfg, self.model)
        self.ce_fn = ce_fn
        self.optimizer = builders.build_optimizer(cfg, self.model)
        self.loss_module: torch.nn.Module = _LossModule(self.model, self.loss_fn)
        if ctx.enabled:
            from torch.nn.parallel import DistributedDataParallel

            self.loss_module = DistributedDataParallel(
                self.loss_module, device_ids=[device.index] if device.type == "cuda" else None,
                find_unused_parameters=cfg["ddp"]["find_unused_parameters"])
        global_batch = cfg["data"]["batch_size"] * ctx.world_size
        self.order = EpochOrder(len(train_set), seed=cfg["seed"], global_batch=global_batch,
                                steps_per_epoch=cfg["steps_per_epoch"], rank=ctx.rank, world_size=ctx.world_size)
        data = cfg["data"]
        self.samples = SeededSamples(train_set, train_transform_factory(data["crop"], flip=data["flip"],
                                                                        jitter=data["jitter"]))
        self.amp = cfg["amp"] and device.type == "cuda"
        stop = cfg["early_stop"]
        self.stopper = EarlyStopState(stop["criterion"], stop["patience"], stop["min_delta"])
        self.history: list[dict[str, Any]] = []
        self.step = self.epoch = self.step_in_epoch = 0
        self.loss_sum, self.loss_count = 0.0, 0

    # -- helpers -----------------------------------------------------------------------------------
    def autocast(self):
        if self.amp:
            return torch.autocast(device_type="cuda", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def say(self, message: str) -> None:
        if self.ctx.is_main and not self.quiet:
            from tqdm.auto import tqdm

            tqdm.write(message, file=sys.stderr)

    @property
    def best_path(self) -> Path:
        return self.run_dir / "best.safetensors"

    def state(self) -> dict[str, Any]:
        return {"step": self.step, "epoch": self.epoch, "step_in_epoch": self.step_in_epoch,
                "loss_sum": self.loss_sum, "loss_count": self.loss_count, "early_stop": self.stopper.to_dict(),
                "history": self.history, "world_size": self.ctx.world_size, "config_hash": config_hash(self.cfg)}

    def checkpoint(self) -> None:
        if self.ctx.is_main:
            save_checkpoint(self.run_dir, model=self.model, optimizer=self.optimizer, state=self.state(),
                            keep_last=self.cfg["checkpoint"]["keep_last"])
        self.ctx.barrier()

    def restore(self) -> None:
        info = load_checkpoint(self.run_dir, model=self.model, optimizer=self.optimizer)
        if info["world_size"] != self.ctx.world_size:
            raise RsadaptError(f"{self.run_dir}: checkpoint written with {info['world_size']} process(es), resumed "
                               f"with {self.ctx.world_size}; the data order would differ")
        self.step, self.epoch, self.step_in_epoch = info["step"], info["epoch"], info["step_in_epoch"]
        self.loss_sum, self.loss_count = info["loss_sum"], info["loss_count"]
        self.stopper = EarlyStopState.from_dict(info["early_stop"])
        self.history = info["history"]
        if self.ctx.is_main:
            write_metrics(self.run_dir, self.history)
        self.say(f"resumed {self.run_dir} at step {self.step} (epoch {self.epoch + 1}, batch {self.step_in_epoch})")

    # -- evaluation and early stop -------------------------------------------------------------------
    def validate_now(self) -> None:
        spe = self.order.steps_per_epoch
        row: dict[str, Any] = {"step": self.step, "epoch": self.epoch + (1 if self.step_in_epoch == spe else 0),
                               "epoch_float": round(self.step / spe, 6),
                               "lr": self.optimizer.param_groups[0]["lr"],
                               "loss": self.loss_sum / self.loss_count if self.loss_count else None}
        data = self.cfg["data"]
        devices = [self.device.index or 0] if self.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):  # evaluating never moves the training RNG
            row.update(validate(self.model, self.val_set, loss_fn=self.loss_fn, ctx=self.ctx, device=self.device,
                                batch_size=data["val_batch_size"], max_samples=data["val_max_samples"],
                                ce_fn=self.ce_fn, autocast=self.autocast,
                                loss_needs_gt=self.cfg["manner"] == "supervised"))
        self.loss_sum, self.loss_count = 0.0, 0
        monitor = self.stopper.monitor
        if monitor is not None and monitor not in row:
            raise RsadaptError(f"early_stop.criterion={self.stopper.criterion}: {monitor} could not be computed on "
                               f"the validation set {self.cfg['data']['val'] or self.cfg['data']['train']!r}"
                               f"{' (no ground truth)' if monitor == 'val_loss' else ''}")
        improved = self.stopper.update(row)
        row["best"] = improved
        self.history.append(row)
        if self.ctx.is_main:
            if improved:
                save_weights(self.model, self.best_path, {"step": self.step, "epoch_float": row["epoch_float"],
                                                          monitor: row[monitor]})
            write_metrics(self.run_dir, self.history)
        shown = " ".join(f"{k}={v:.4g}" for k, v in row.items()
                         if k in ("loss", "val_loss", "ce", "epe", "d1") and v is not None)
        self.say(f"step {self.step} epoch {row['epoch_float']:.2f}: {shown}{'  *best' if improved else ''}")

    def eval_due(self, end_of_epoch: bool) -> bool:
        every = self.cfg["early_stop"]["every_steps"]
        return self.step % every == 0 if every else end_of_epoch

    def checkpoint_due(self, end_of_epoch: bool) -> bool:
        every = self.cfg["checkpoint"]["every_steps"]
        return self.step % every == 0 if every else end_of_epoch

    # -- the loop ----------------------------------------------------------------------------------
    def train_step(self, batch: dict[str, Any]) -> float:
        batch = {k: (v.to(self.device, non_blocking=True) if isinstance(v, torch.Tensor) else v)
                 for k, v in batch.items()}
        self.model.train()
        if self.cfg["model"].get("freeze_bn"):
            for m in self.model.modules():
                if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                    m.eval()
        with self.autocast():
            total = self.loss_module(batch)
        value = float(total.detach())
        # every rank sees the same mean, so all of them stop together on a NaN anywhere
        mean_loss = self.ctx.all_sum([value])[0] / self.ctx.world_size
        if not math.isfinite(mean_loss):
            self.fail_non_finite(mean_loss)
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        clip = self.cfg["optim"]["grad_clip"]
        if clip:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), clip)
        self.optimizer.step()
        return mean_loss

    def fail_non_finite(self, value: float) -> None:
        steps = list_checkpoints(self.run_dir)
        kept = f"last good checkpoint: {checkpoint_paths(self.run_dir, steps[-1])[1]}" if steps else "no checkpoint yet"
        if self.ctx.is_main and self.history and self.cfg["log"]["curves"]:
            plot_curves(self.run_dir, self.history, best_step=self.stopper.best_step)
        raise TrainingDiverged(f"non-finite training loss ({value}) at step {self.step + 1} (epoch {self.epoch + 1}, "
                               f"batch {self.step_in_epoch + 1}); stopped, {kept}")

    def run(self, resume: bool) -> TrainResult:
        cfg = self.cfg
        spe = self.order.steps_per_epoch
        max_steps = cfg["max_steps"] or spe * cfg["epochs"]
        if resume:
            self.restore()
        elif cfg["early_stop"]["eval_at_start"]:
            self.validate_now()
        stop_reason = "early_stop" if self.stopper.stop else ""
        while not stop_reason and self.epoch < cfg["epochs"] and self.step < max_steps:
            for group in self.optimizer.param_groups:
                group["lr"] = builders.learning_rate(cfg, self.epoch)
            loader = epoch_loader(self.samples, self.order, self.epoch, self.step_in_epoch,
                                  num_workers=cfg["data"]["num_workers"], pin_memory=self.device.type == "cuda")
            bar = _progress(spe, self.step_in_epoch, f"epoch {self.epoch + 1}/{cfg['epochs']}", not self.interactive)
            for batch in loader:
                loss = self.train_step(batch)
                self.step += 1
                self.step_in_epoch += 1
                self.loss_sum += loss
                self.loss_count += 1
                bar.update(1)
                bar.set_postfix(loss=f"{loss:.4g}", refresh=False)
                end_of_epoch = self.step_in_epoch == spe
                if self.eval_due(end_of_epoch):
                    self.validate_now()
                if self.stopper.stop:
                    stop_reason = self.stopper.reason
                elif self.step >= max_steps:
                    stop_reason = "max_steps" if cfg["max_steps"] else "epochs"
                if end_of_epoch:
                    self.epoch, self.step_in_epoch = self.epoch + 1, 0
                if self.checkpoint_due(end_of_epoch) or stop_reason:
                    self.checkpoint()
                if stop_reason:
                    break
            bar.close()
        return self.finish(stop_reason or "epochs")

    def finish(self, stop_reason: str) -> TrainResult:
        from .final import select_and_measure, write_final

        if not self.history or self.history[-1]["step"] != self.step:
            self.validate_now()
        steps = list_checkpoints(self.run_dir)
        if not steps or steps[-1] != self.step:
            self.checkpoint()
        self.ctx.barrier()
        best = self.best_path if self.best_path.exists() and self.stopper.monitor else None
        metrics = select_and_measure(self, best)  # loads the selected weights; every rank measures
        final_dir = None
        if self.ctx.is_main:
            if self.cfg["log"]["curves"]:
                plot_curves(self.run_dir, self.history, best_step=self.stopper.best_step)
            final_dir = write_final(self, metrics, stop_reason)
        self.ctx.barrier()
        stop_epoch = self.epoch + (1 if self.step_in_epoch else 0)
        self.say(f"stopped ({stop_reason}) at step {self.step}, epoch {stop_epoch}"
                 f"{f'; best at step {self.stopper.best_step}' if best else ''}; final model: {final_dir}")
        return TrainResult(self.run_dir, best, final_dir or self.run_dir / "final", list(self.history), stop_epoch,
                           stop_reason, self.step, self.stopper.best_step if best else None)
