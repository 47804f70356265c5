"""The trainer: one run of a recipe in a run directory, on this rank (:class:`Trainer`).

Per optimiser step: the learning rate from the step (:mod:`.schedule`), ``grad_accum``
micro-batches through the network under autocast, the recipe's loss (:mod:`.validation`),
unscale (fp16), clip, step. Every ``log_every`` steps a row of ``metrics.jsonl`` (:mod:`.runlog`),
every ``val_every`` steps the validation loss on the val split, every ``checkpoint_every``
steps a complete checkpoint (:mod:`cnstrain.checkpoint`) holding everything needed to continue
bit for bit: weights, optimiser, grad scaler, RNG states, step, best validation, the time spent
and the loader's position (:meth:`Trainer.state`).

Running the same recipe on an existing run directory resumes from its latest complete
checkpoint; a different recipe is refused with the differing keys listed (:mod:`.start`).
Under ``torchrun`` it trains with DistributedDataParallel (:mod:`.distributed`); each rank
reads its own part of the data; rank 0 writes checkpoints and logs and starts the DAgger
collectors (:mod:`.collectors`).
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

import torch

from ..checkpoint import (complete_checkpoints, latest_checkpoint, load_checkpoint, prune, prune_store, pull_checkpoint,
                          push_checkpoint, save_checkpoint)
from ..model import CNSNet
from ..recipe import TrainRecipe
from .collectors import prepare_dagger, start_collectors, stop_collectors, trainer_threads
from .distributed import autocast_for, init_distributed, pick_device
from .runlog import RunLog, plot_losses
from .schedule import lr_at, teacher_at
from .start import check_recipe, load_initial_weights
from .streams import Streams
from .validation import recipe_loss, recipe_view, to_device, validation_loss


def param_groups(model: torch.nn.Module, weight_decay: float):
    """Decoupled weight decay on weight matrices and kernels; none on biases, norms, tokens."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (decay if p.ndim >= 2 else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def fit(recipe: TrainRecipe, run_dir: str | Path, progress: bool = True) -> dict:
    """Train (or resume) ``recipe`` in ``run_dir``; returns a summary of the run
    (:meth:`Trainer.fit`)."""
    return Trainer(recipe, run_dir, progress).fit()


class Trainer:
    """One run on this rank. Construction does the set-up (device, threads, process group,
    the recipe check, the DAgger manifest, the seeded model, optimiser, scaler and data);
    :meth:`fit` resumes or initialises, trains and closes.

    State: ``model`` (the CNSNet) and ``net`` (the same, DDP-wrapped under torchrun),
    ``optimizer``, ``scaler``, ``streams``, ``log``; ``step`` (optimiser steps done),
    ``best_val`` / ``best_step`` (lowest validation loss so far and its step), ``spent_s`` (time
    in the training loop, summed over resumes). Checkpoints hold what :meth:`state` gives
    besides the weights, optimiser, scaler and RNG states.
    """

    def __init__(self, recipe: TrainRecipe, run_dir: str | Path, progress: bool = True):
        self.recipe, self.run_dir, self.progress = recipe, Path(run_dir), progress
        t = recipe.train
        self.device = pick_device(recipe)
        threads = trainer_threads(recipe, self.device)
        if threads:
            torch.set_num_threads(threads)
        self.dist = init_distributed(self.device)
        autocast_for(recipe, self.device)  # fail early on an impossible AMP mode
        check_recipe(self.run_dir, recipe, self.dist.main)
        if self.dist.main and recipe.dagger.enabled:
            prepare_dagger(recipe)

        torch.manual_seed(t.seed)
        self.model = CNSNet(recipe.model).to(self.device)
        for name in t.freeze:
            getattr(self.model, name).requires_grad_(False)
        self.net = self.model
        self.optimizer = torch.optim.AdamW(
            param_groups(self.model, recipe.optim.weight_decay),
            lr=recipe.optim.lr,
            betas=(recipe.optim.beta1, recipe.optim.beta2),
            eps=recipe.optim.eps,
        )
        # The scaler exists before a checkpoint is loaded, so its state can be restored.
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=t.amp == "fp16")
        self.streams = Streams(recipe, self.dist.rank, self.dist.world_size)
        self.log: RunLog | None = None
        self.bar = None  # the progress bar, from fit on
        self.params: list[torch.nn.Parameter] = []  # the trainable ones, from fit on
        self.step, self.best_val, self.best_step, self.spent_s = 0, None, None, 0.0
        self.store = None  # train.checkpoint_store's root: a copy of every checkpoint
        if t.checkpoint_store:
            from cnsdata.storage import open_root, parse_storage_options

            self.store = open_root(t.checkpoint_store, parse_storage_options(recipe.data.storage_options))

    # ------------------------------------------------------------------ the run

    def fit(self) -> dict:
        """Resume or initialise (:meth:`start`), train until ``train.steps`` or the wall-clock
        budget, stop the collectors and the loader, plot. Returns {run_dir, step, best_val,
        best_step}, or {run_dir, step, best_val, resumed: True} when there was nothing to do."""
        recipe, t, main = self.recipe, self.recipe.train, self.dist.main
        self.start()
        if self.finished:
            if main:
                print(f"cnstrain fit: {self.run_dir} already reached step {self.step} of {t.steps}"
                      + (" (wall-clock budget spent)" if self.step < t.steps else "") + "; nothing to do")
            return {"run_dir": str(self.run_dir), "step": self.step, "best_val": self.best_val, "resumed": True}

        if self.dist.world_size > 1:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.net = torch.nn.parallel.DistributedDataParallel(self.model, device_ids=ids)
        self.log = RunLog(self.run_dir, self.step, main)
        from tqdm import tqdm

        self.bar = tqdm(total=t.steps, initial=self.step, unit="step", desc=recipe.name,
                        disable=not (self.progress and main), dynamic_ncols=True)
        self.params = self.model.trainable_parameters()
        self.model.train()
        collectors = start_collectors(recipe, self.run_dir) if main and recipe.dagger.enabled else []
        try:
            self.loop()
        finally:
            stop_collectors(collectors)
            self.streams.close()
        self.bar.close()
        self.log.close()
        plot = plot_losses(self.run_dir) if main else None
        if main:
            print(f"cnstrain fit: {recipe.name} reached step {self.step}; run directory {self.run_dir}"
                  + (f"; loss curves {plot}" if plot else ""))
        return {"run_dir": str(self.run_dir), "step": self.step, "best_val": self.best_val, "best_step": self.best_step}

    def start(self) -> None:
        """Continue from the run's latest complete checkpoint; or, in a new run with
        ``train.init_from`` / ``init_modules``, load those weights and write them as checkpoint
        0 (a resume, and DAgger collectors, start from it); or keep the seeded initialisation."""
        t, main = self.recipe.train, self.dist.main
        if self.store is not None:  # every rank: ranks on other machines have no run directory
            pulled = pull_checkpoint(self.store, self.run_dir)
            if pulled is not None and main:
                print(f"cnstrain fit: took {pulled.name} from {self.store}")
        ckpt = latest_checkpoint(self.run_dir)
        if ckpt is not None:
            state = load_checkpoint(ckpt, self.model, self.optimizer, self.scaler)
            self.step, self.best_val, self.best_step = state["step"], state.get("best_val"), state.get("best_step")
            self.spent_s = float(state.get("train_seconds", 0.0))
            self.streams.load_state_dict(state["loader"])
            if main:
                print(f"cnstrain fit: resuming {self.run_dir} from step {self.step} ({ckpt.name})")
        elif t.init_from or t.init_modules:
            fresh = load_initial_weights(self.model, self.recipe)
            if main:
                self.save()
                parts = ([t.init_from] if t.init_from else []) + list(t.init_modules)
                print(f"cnstrain fit: {self.recipe.name} starts from the weights of {', '.join(parts)}"
                      + (f" (fresh: {', '.join(fresh)})" if fresh else ""))

    @property
    def budget_s(self) -> float:
        """``train.max_minutes`` in seconds (0: no budget)."""
        return self.recipe.train.max_minutes * 60.0

    @property
    def finished(self) -> bool:
        """Whether ``train.steps`` are done or the wall-clock budget is spent."""
        return self.step >= self.recipe.train.steps or bool(self.budget_s and self.spent_s >= self.budget_s)

    def state(self) -> dict:
        """The trainer's part of a checkpoint (``trainer.json``)."""
        return {
            "step": self.step,
            "loader": self.streams.state_dict(),
            "best_val": self.best_val,
            "best_step": self.best_step,
            "train_seconds": self.spent_s,
            "recipe": self.recipe.to_dict(),
        }

    # ------------------------------------------------------------------ the loop

    def loop(self) -> None:
        """Optimiser steps until ``train.steps``, or until the wall-clock budget is spent (then
        the step is logged, validated and checkpointed like the last one)."""
        t = self.recipe.train
        self._t_window, self._samples_window = time.perf_counter(), 0
        t_last = self._t_window
        while self.step < t.steps:
            lr, sums, names, grad_norm = self.optimizer_step()
            self.step += 1
            self.streams.after_step(self.step)
            now = time.perf_counter()
            self.spent_s, t_last = self.spent_s + (now - t_last), now
            # Under DDP rank 0 decides for everyone.
            stop = bool(self.budget_s) and self.dist.main_decides(self.spent_s >= self.budget_s)
            self.dist.mean_(sums)
            last = self.step == t.steps or stop
            if self.step % t.log_every == 0 or last:
                self.log_train(lr, sums, names, grad_norm, now)
            if t.val_every and (self.step % t.val_every == 0 or last):
                self.validate()
            if self.step % t.checkpoint_every == 0 or last:
                self.checkpoint()
            self.bar.update(1)
            if stop:
                if self.dist.main:
                    print(f"cnstrain fit: wall-clock budget of {t.max_minutes:g} min spent at step {self.step}")
                break

    def optimizer_step(self) -> tuple[float, torch.Tensor, list[str], float]:
        """Optimiser step ``self.step`` over ``train.grad_accum`` micro-batches (gradients
        synchronised on the last one only). Returns the learning rate, [total, *terms] of this
        rank averaged over the micro-batches (float64), the terms' names and the gradient norm
        before clipping."""
        recipe, t = self.recipe, self.recipe.train
        lr = lr_at(self.step, recipe)
        for g in self.optimizer.param_groups:
            g["lr"] = lr
        self.optimizer.zero_grad(set_to_none=True)
        sums = None
        for micro in range(t.grad_accum):
            batch = recipe_view(to_device(self.streams.next_batch(), self.device), recipe)
            sync = micro == t.grad_accum - 1 or self.dist.world_size == 1
            ctx = self.net.no_sync() if (not sync and hasattr(self.net, "no_sync")) else contextlib.nullcontext()
            with ctx:
                with autocast_for(recipe, self.device):
                    extra = {}
                    if (recipe.model.turn_head and recipe.loss.turn > 0) or recipe.train.label_turns:  # the true turn
                        from ..model.align import turns_from_labels

                        extra["turns"] = turns_from_labels(batch["label"])
                    out = self.net(batch["current"], batch["desired"], batch.get("match_xy"), teacher_at(self.step, recipe),
                                   **extra)
                total, terms = recipe_loss(out, batch, recipe)
                self.scaler.scale(total / t.grad_accum).backward()
            values = torch.tensor([float(total.detach())] + [float(v.detach()) for v in terms.values()],
                                  dtype=torch.float64) / t.grad_accum
            sums = values if sums is None else sums + values
            self._samples_window += batch["label"].shape[0] * self.dist.world_size
        self.scaler.unscale_(self.optimizer)
        if recipe.optim.grad_clip > 0:
            grad_norm = float(torch.nn.utils.clip_grad_norm_(self.params, recipe.optim.grad_clip))
        else:
            grad_norm = float(torch.norm(torch.stack([p.grad.norm() for p in self.params if p.grad is not None])))
        self.scaler.step(self.optimizer)
        self.scaler.update()
        return lr, sums, list(terms), grad_norm

    def log_train(self, lr: float, sums: torch.Tensor, names: list[str], grad_norm: float, now: float) -> None:
        """The training row of step ``self.step`` (throughput over the steps since the last row)."""
        t = self.recipe.train
        row = {
            "step": self.step,
            "loss": float(sums[0]),
            **{key: float(v) for key, v in zip(names, sums[1:])},
            "lr": lr,
            **({"teacher": teacher_at(self.step - 1, self.recipe)} if t.teacher_matches_steps else {}),
            "grad_norm": grad_norm,
            "samples_per_s": self._samples_window / max(now - self._t_window, 1e-9),
            "epoch": self.streams.epoch,
            "corrupt_shards_skipped": self.streams.corrupt_skipped,
            "source_samples": list(self.streams.source_samples),
        }
        if t.amp == "fp16":
            row["grad_scale"] = float(self.scaler.get_scale())
        self.log.write(row)
        self.bar.set_postfix(loss=f"{row['loss']:.3f}", lr=f"{lr:.2e}")
        self._t_window, self._samples_window = now, 0

    def validate(self) -> None:
        """The validation row of step ``self.step``; a new lowest ``val_loss`` becomes the best."""
        val = validation_loss(self.model, self.streams.val_iter, self.recipe, self.device)
        if val is not None:
            self.log.write({"step": self.step, **val})
            if self.best_val is None or val["val_loss"] < self.best_val:
                self.best_val, self.best_step = val["val_loss"], self.step

    def checkpoint(self) -> None:
        """Checkpoint ``self.step`` (rank 0; older ones pruned, the best kept); all ranks wait."""
        if self.dist.main:
            self.save()
        self.dist.barrier()

    def save(self) -> None:
        """Write checkpoint ``self.step`` and prune the older ones; with
        ``train.checkpoint_store``, upload it and prune the store alike."""
        path = save_checkpoint(self.run_dir, self.step, self.model, self.optimizer, self.scaler, self.state())
        prune(self.run_dir, self.recipe.train.keep_last, self.best_step)
        if self.store is not None:
            push_checkpoint(self.store, path)
            prune_store(self.store, {p.name for p in complete_checkpoints(self.run_dir)})
