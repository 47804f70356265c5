"""``cnstrain fit RECIPE``: recipe-driven, resumable, mixed-precision training.

The loop, per optimiser step: learning rate from the step (warm-up then cosine), ``grad_accum``
micro-batches through the network under autocast, the loss (L1 on the log-norm, 1 - cos on the
direction), unscale (fp16), clip, step. Every ``val_every`` steps the validation loss on the val
split; every ``checkpoint_every`` steps a complete checkpoint (cnstrain.checkpoint) holding
everything needed to continue bit for bit: weights, optimiser, grad scaler, RNG states, step and
the loader's position.

Running the same command on an existing run directory resumes from its latest complete
checkpoint; a different recipe is refused with the differing keys listed.

Under ``torchrun`` (WORLD_SIZE > 1) it trains with DistributedDataParallel (gloo on the CPU,
nccl on GPUs); each rank reads its own part of the data; rank 0 writes checkpoints and logs.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from cnsdata.config import add_set_argument, from_dict
from cnsdata.errors import UserError
from cnsdata.fileio import atomic_write_text

from .checkpoint import latest_checkpoint, load_checkpoint, prune, save_checkpoint
from .losses import match_accuracy, matching_loss, refine_errors, refine_loss, servo_loss, visibility_loss
from .model import CNSNet
from .recipe import TrainRecipe, load_train_recipe, recipe_differences


def teacher_at(step: int, recipe: TrainRecipe) -> float:
    """Share of the ground-truth matches in the controller's S at optimiser step ``step``
    (``train.teacher_matches_steps``): 1 at step 0, falling linearly to 0."""
    n = recipe.train.teacher_matches_steps
    return max(0.0, 1.0 - step / n) if n else 0.0


def lr_at(step: int, recipe: TrainRecipe) -> float:
    """Learning rate of optimiser step ``step`` (0-based): linear warm-up, then cosine decay."""
    base, s = recipe.optim.lr, recipe.schedule
    if step < s.warmup_steps:
        return base * (step + 1) / s.warmup_steps
    span = max(1, recipe.train.steps - s.warmup_steps)
    progress = min(1.0, (step - s.warmup_steps) / span)
    return base * (s.min_lr_ratio + (1 - s.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


@dataclass
class Dist:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as tdist

    if not tdist.is_initialized():
        tdist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Dist(tdist.get_rank(), tdist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def pick_device(recipe: TrainRecipe) -> torch.device:
    want = recipe.train.device
    if want == "cuda" or (want == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise UserError("train.device = 'cuda' but no CUDA device is available")
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return torch.device("cpu")


def autocast_for(recipe: TrainRecipe, device: torch.device):
    amp = recipe.train.amp
    if amp == "off":
        return contextlib.nullcontext()
    if amp == "fp16" and device.type != "cuda":
        raise UserError("train.amp = 'fp16' needs a CUDA device (use 'bf16' on the CPU)")
    return torch.autocast(device.type, dtype=torch.bfloat16 if amp == "bf16" else torch.float16)


def param_groups(model: torch.nn.Module, weight_decay: float):
    """Decoupled weight decay on weight matrices and kernels; none on biases, norms, tokens."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (decay if p.ndim >= 2 else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


class RunLog:
    """metrics.jsonl + TensorBoard, rank 0 only; a resume cuts both back to the resumed step
    so no curve is duplicated."""

    def __init__(self, run_dir: Path, start_step: int, enabled: bool):
        self.enabled = enabled
        self.path = run_dir / "metrics.jsonl"
        self.tb = None
        if not enabled:
            return
        if self.path.exists():
            kept = [ln for ln in self.path.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= start_step]
            atomic_write_text(self.path, "".join(ln + "\n" for ln in kept))
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run_dir / "tensorboard"), purge_step=start_step + 1)
        except ImportError:  # tensorboard is optional at run time
            self.tb = None

    def write(self, row: dict) -> None:
        if not self.enabled:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps(row, sort_keys=True) + "\n")
        if self.tb is not None:
            for k, v in row.items():
                if k != "step" and isinstance(v, (int, float)):
                    self.tb.add_scalar(k, v, row["step"])

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def read_metrics(run_dir: str | Path) -> list[dict]:
    p = Path(run_dir) / "metrics.jsonl"
    return [json.loads(ln) for ln in p.read_text().splitlines() if ln.strip()] if p.exists() else []


def plot_losses(run_dir: Path) -> Path | None:
    rows = read_metrics(run_dir)
    train = [r for r in rows if "loss" in r]
    val = [r for r in rows if "val_loss" in r]
    if not train:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = ["loss", "loss_norm", "loss_dir"] + [k for k in ("loss_match", "loss_refine", "loss_vis") if k in train[0]]
    has_acc = any("val_match_acc" in r for r in val)
    fig, axes = plt.subplots(1, len(keys) + has_acc, figsize=(4.4 * (len(keys) + has_acc), 3.6))
    if has_acc:
        acc = [r for r in val if "val_match_acc" in r]
        axes[-1].plot([r["step"] for r in acc], [r["val_match_acc"] for r in acc], "o-", ms=3, label="val match accuracy")
        axes[-1].set_ylim(0, 1)
        axes[-1].set_xlabel("step")
        axes[-1].set_title("match accuracy")
        axes[-1].grid(alpha=0.3)
        axes[-1].legend(fontsize=8)
    for ax, key in zip(axes, keys):
        ax.plot([r["step"] for r in train], [r[key] for r in train], label=f"train {key}", lw=1)
        vkey = "val_" + key
        if val and vkey in val[0]:
            ax.plot([r["step"] for r in val], [r[vkey] for r in val], "o-", label=f"val {key}", ms=3)
        ax.set_xlabel("step")
        ax.set_title(key)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(run_dir.name)
    fig.tight_layout()
    out = run_dir / "plots" / "loss.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


class Streams:
    """The training and validation data of a recipe, for one rank.

    Training batches come from one :class:`~cnstrain.data.StreamLoader` epoch after epoch (its
    state, saved in checkpoints, is epoch + position + the epoch's shard list). Validation
    always reads the first ``val_batches`` batches of the val split in file order, so every
    validation sees the same samples. With live sources and ``data.rescan_every`` > 0 the
    manifests are re-read every that many steps (a new epoch starts there).
    """

    def __init__(self, recipe: TrainRecipe, rank: int, world_size: int):
        from .data import AugmentConfig, LoaderConfig, ShardStream, StreamLoader

        d = recipe.data
        self.recipe, self.rank, self.world_size = recipe, rank, world_size
        weights = tuple(s.weight for s in d.sources)
        self.config = LoaderConfig(
            datasets=tuple(s.path for s in d.sources),
            weights=None if len(weights) == 1 else weights,
            epoch_samples=d.epoch_samples or None,
            batch_size=recipe.train.batch_size,
            image_size=(recipe.model.image_size, recipe.model.image_size),
            seed=recipe.train.seed,
            augment=AugmentConfig() if d.augment else None,
            skip_corrupt=d.skip_corrupt,
            matches=(recipe.model.image_size // recipe.model.patch,) * 2 if recipe.matches else None,
        )
        self._loader_cls, self._stream_cls = StreamLoader, ShardStream
        self.train = StreamLoader(ShardStream(self.config, "train", rank, world_size), d.workers)
        self._gen = None
        self.live = any(s.live for s in d.sources)
        self.source_samples = [0] * len(d.sources)

    def _epochs(self):
        while True:
            yield from self.train

    def next_batch(self) -> dict:
        if self._gen is None:
            self._gen = self._epochs()
        batch = next(self._gen)
        for i, n in enumerate(torch.bincount(batch["source"], minlength=len(self.source_samples)).tolist()):
            self.source_samples[i] += n
        return batch

    def after_step(self, step: int) -> None:
        every = self.recipe.data.rescan_every
        if self.live and every and step % every == 0:
            self.close()
            self.train.stream.next_epoch()

    def close(self) -> None:
        if self._gen is not None:
            self._gen.close()  # stops the DataLoader's workers
            self._gen = None

    def val_iter(self):
        """A fresh iterator over the val split, or None when the data has no val samples."""
        try:
            stream = self._stream_cls(self.config.for_validation(), "val", self.rank, self.world_size)
        except UserError:
            return None
        return iter(self._loader_cls(stream, 0))

    @property
    def epoch(self) -> int:
        return self.train.epoch

    @property
    def corrupt_skipped(self) -> int:
        return int(self.train.stats.get("corrupt_shards", 0))

    def state_dict(self) -> dict:
        return self.train.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.close()
        self.train.load_state_dict(state)


def prepare_dagger(recipe: TrainRecipe) -> None:
    """Create the DAgger dataset's (empty) manifest, so the loader can list the live source
    before the first shard arrives."""
    from cnsdata.dagger import ensure_manifest, load_dagger_recipe

    dg = recipe.dagger
    if not any(Path(s.path).resolve() == Path(dg.out).resolve() and s.live for s in recipe.data.sources):
        raise UserError(f"dagger.out {dg.out!r} must also be a [[data.sources]] entry with live = true")
    data_recipe, settings = load_dagger_recipe(dg.recipe)
    Path(dg.out).mkdir(parents=True, exist_ok=True)
    ensure_manifest(Path(dg.out), data_recipe, settings)


def start_collectors(recipe: TrainRecipe, run_dir: Path) -> list:
    """Start the DAgger collector processes beside the trainer (the paper's second sampling
    process); they wait for the run's first checkpoint."""
    import subprocess
    import sys

    dg = recipe.dagger
    cmd = [sys.executable, "-m", "cnstrain", "dagger", "--run", str(run_dir), "--out", dg.out, "--recipe", dg.recipe,
           "--workers", str(dg.workers)]
    if dg.episodes:
        cmd += ["--episodes", str(dg.episodes)]
    run_dir.mkdir(parents=True, exist_ok=True)
    log = open(run_dir / "dagger.log", "a")
    return [(subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT), log)]


def stop_collectors(collectors: list, grace_s: float = 10.0) -> None:
    """Stop the collectors: at most their unfinished shards are lost."""
    import signal

    for proc, log in collectors:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(grace_s)
            except Exception:
                proc.kill()
                proc.wait()
        log.close()


def _check_recipe(run_dir: Path, recipe: TrainRecipe, main: bool) -> None:
    path = run_dir / "recipe.json"
    if path.exists():
        started = json.loads(path.read_text())
        try:  # keys added since the run started take their defaults, as the run had them
            started = from_dict(TrainRecipe, started, path).to_dict()
        except UserError:
            pass  # keys that no longer exist: compare as stored, and list them
        diff = recipe_differences(started, recipe.to_dict())
        if diff:
            raise UserError(f"was started with a different recipe; differing keys: {', '.join(diff)}", run_dir)
    elif main:
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(recipe.to_dict(), indent=1, sort_keys=True))


def _to(batch: dict, device: torch.device) -> dict:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


def recipe_loss(out, batch: dict, recipe: TrainRecipe) -> tuple[torch.Tensor, dict]:
    """The recipe's weighted loss of one batch and its terms (detached floats are the caller's):
    (total, {"loss_norm", "loss_dir"[, "loss_match"][, "loss_refine", "loss_vis"]})."""
    w = recipe.loss
    total, ln, ld = servo_loss(out, batch["label"], w.norm, w.direction)
    terms = {"loss_norm": ln, "loss_dir": ld}
    if "match_xy" in batch and out.log_scores is not None:
        terms["loss_match"] = matching_loss(out, batch["match_xy"], w.matching_target)
        if out.refined_xy is not None:
            terms["loss_refine"] = refine_loss(out, batch["match_xy"])
            terms["loss_vis"] = visibility_loss(out, batch["match_xy"])
        for key, weight in (("loss_match", w.matching), ("loss_refine", w.refine), ("loss_vis", w.visibility)):
            if key in terms and weight > 0:
                total = total + weight * terms[key]
    return total, terms


@torch.no_grad()
def validation_loss(model, loader_factory, recipe: TrainRecipe, device) -> dict | None:
    """Validation on the first ``val_batches`` batches of the val split: ``val_loss`` (the
    velocity terms with the recipe's weights, comparable across matching weights),
    ``val_loss_norm``, ``val_loss_dir``, and with ground-truth matches ``val_loss_match`` and
    ``val_match_acc`` (share of seen patches matched within one patch); with a refiner also
    ``val_loss_refine``, ``val_loss_vis``, ``val_refine_px`` / ``val_refine_px_median`` (end-point
    error in model pixels of the refined matches in reach) and ``val_vis_acc``."""
    it = loader_factory()
    if it is None:
        return None
    model.eval()
    sums, n, hits, seen = {}, 0, 0.0, 0
    errors, vis_hits, vis_n = [], 0, 0
    w = recipe.loss
    with autocast_for(recipe, device):
        for i, batch in enumerate(it):
            if i >= recipe.train.val_batches:
                break
            b = _to(batch, device)
            out = model(b["current"], b["desired"], b.get("match_xy"))
            _total, terms = recipe_loss(out, b, recipe)
            k = b["label"].shape[0]
            row = {"val_loss": w.norm * float(terms["loss_norm"]) + w.direction * float(terms["loss_dir"]),
                   **{"val_" + key: float(v) for key, v in terms.items()}}
            for key, v in row.items():
                sums[key] = sums.get(key, 0.0) + v * k
            n += k
            if "match_xy" in b:
                acc, m = match_accuracy(out, b["match_xy"])
                if m:
                    hits, seen = hits + acc * m, seen + m
                if out.refined_xy is not None:
                    errors.append(refine_errors(out, b["match_xy"]).cpu())
                    truth = torch.isfinite(b["match_xy"]).all(dim=-1)
                    vis_hits += int(((out.visibility_logit > 0) == truth).sum())
                    vis_n += truth.numel()
    model.train()
    if not n:
        return None
    result = {k: v / n for k, v in sums.items()}
    if seen:
        result["val_match_acc"] = hits / seen
    if errors and sum(e.numel() for e in errors):
        px = torch.cat(errors) * recipe.model.patch
        result["val_refine_px"] = float(px.mean())
        result["val_refine_px_median"] = float(px.median())
    if vis_n:
        result["val_vis_acc"] = vis_hits / vis_n
    return result


def fit(recipe: TrainRecipe, run_dir: str | Path, progress: bool = True) -> dict:
    """Train (or resume) ``recipe`` in ``run_dir``; returns a summary of the run."""
    run_dir = Path(run_dir)
    t_cfg = recipe.train
    device = pick_device(recipe)
    if t_cfg.threads:
        torch.set_num_threads(t_cfg.threads)
    elif recipe.dagger.enabled and device.type == "cpu":
        # The collectors render and run the policy on the same cores: leave them theirs.
        # Oversubscribed, the trainer's thread pool stalls whenever one thread is preempted
        # (measured beside one collector on 2 cores: 6.6 samples/s with 2 threads, 33 with 1).
        torch.set_num_threads(max(1, (os.cpu_count() or 1) - recipe.dagger.workers))
    dist = init_distributed(device)
    autocast_for(recipe, device)  # fail early on an impossible AMP mode
    _check_recipe(run_dir, recipe, dist.main)

    if dist.main and recipe.dagger.enabled:
        prepare_dagger(recipe)

    torch.manual_seed(t_cfg.seed)
    model = CNSNet(recipe.model).to(device)
    for name in t_cfg.freeze:
        getattr(model, name).requires_grad_(False)
    optimizer = torch.optim.AdamW(
        param_groups(model, recipe.optim.weight_decay),
        lr=recipe.optim.lr,
        betas=(recipe.optim.beta1, recipe.optim.beta2),
        eps=recipe.optim.eps,
    )
    # The scaler exists before a checkpoint is loaded, so its state can be restored.
    scaler = torch.amp.GradScaler(device.type, enabled=t_cfg.amp == "fp16")
    streams = Streams(recipe, dist.rank, dist.world_size)

    step, best_val, best_step, spent_s = 0, None, None, 0.0
    ckpt = latest_checkpoint(run_dir)
    if ckpt is not None:
        state = load_checkpoint(ckpt, model, optimizer, scaler)
        step, best_val, best_step = state["step"], state.get("best_val"), state.get("best_step")
        spent_s = float(state.get("train_seconds", 0.0))
        streams.load_state_dict(state["loader"])
        if dist.main:
            print(f"cnstrain fit: resuming {run_dir} from step {step} ({ckpt.name})")
    elif t_cfg.init_from or t_cfg.init_modules:
        fresh = init_weights(model, t_cfg.init_from) if t_cfg.init_from else []
        for entry in t_cfg.init_modules:
            name, _, source = (part.strip() for part in entry.partition("="))
            init_weights(model, source, (name,))
            fresh = [m for m in fresh if m != name]
        if dist.main:
            # The starting point is checkpoint 0: a resume, and DAgger collectors, start from it.
            save_checkpoint(run_dir, 0, model, optimizer, scaler, _trainer_state(0, streams, None, None, 0.0, recipe))
            parts = ([t_cfg.init_from] if t_cfg.init_from else []) + list(t_cfg.init_modules)
            print(f"cnstrain fit: {recipe.name} starts from the weights of {', '.join(parts)}"
                  + (f" (fresh: {', '.join(fresh)})" if fresh else ""))
    budget_s = t_cfg.max_minutes * 60.0
    if step >= t_cfg.steps or (budget_s and spent_s >= budget_s):
        if dist.main:
            print(f"cnstrain fit: {run_dir} already reached step {step} of {t_cfg.steps}"
                  + (" (wall-clock budget spent)" if step < t_cfg.steps else "") + "; nothing to do")
        return {"run_dir": str(run_dir), "step": step, "best_val": best_val, "resumed": True}

    net = model
    if dist.world_size > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    log = RunLog(run_dir, step, dist.main)
    from tqdm import tqdm

    bar = tqdm(total=t_cfg.steps, initial=step, unit="step", desc=recipe.name, disable=not (progress and dist.main), dynamic_ncols=True)
    params = model.trainable_parameters()
    model.train()
    collectors = start_collectors(recipe, run_dir) if dist.main and recipe.dagger.enabled else []
    try:
        step, best_val, best_step = _loop(recipe, run_dir, dist, device, model, net, optimizer, scaler, streams, log, bar,
                                          params, step, best_val, best_step, spent_s)
    finally:
        stop_collectors(collectors)
        streams.close()
    bar.close()
    log.close()
    plot = plot_losses(run_dir) if dist.main else None
    if dist.main:
        print(f"cnstrain fit: {recipe.name} reached step {step}; run directory {run_dir}" + (f"; loss curves {plot}" if plot else ""))
    return {"run_dir": str(run_dir), "step": step, "best_val": best_val, "best_step": best_step}


def init_weights(model: CNSNet, source: str, modules: tuple[str, ...] = ()) -> list[str]:
    """Load the weights of ``source`` (run dir, checkpoint or safetensors) into ``model``: all
    of them, or those of the top-level ``modules`` only. A module the source has none of (a
    refiner new to the model) keeps its initialisation; returns those modules' names. A module
    the source has in part, or with other shapes, is a UserError naming the file."""
    from safetensors.torch import load_file

    from .checkpoint import model_file

    path = model_file(source)
    state = load_file(str(path))
    own = model.state_dict()

    def top(key: str) -> str:
        return key.split(".", 1)[0]

    if modules:
        state = {k: v for k, v in state.items() if top(k) in modules}
    wanted = {k for k in own if not modules or top(k) in modules}
    absent = sorted({top(k) for k in wanted - set(state)})
    partial = [m for m in absent if any(top(k) == m for k in state)] + [m for m in modules if m in absent]
    unexpected = sorted(set(state) - set(own))
    try:
        if partial or unexpected:
            raise ValueError(f"module {(partial or unexpected)[0].split('.')[0]!r} "
                             + ("is missing or incomplete" if partial else "is not in this model"))
        model.load_state_dict(state, strict=False)
    except (RuntimeError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UserError(f"train.init_from: weights do not fit this recipe's model ({first})", path) from None
    return absent


def _trainer_state(step, streams, best_val, best_step, spent_s, recipe) -> dict:
    return {
        "step": step,
        "loader": streams.state_dict(),
        "best_val": best_val,
        "best_step": best_step,
        "train_seconds": spent_s,
        "recipe": recipe.to_dict(),
    }


def _budget_spent(spent_s: float, budget_s: float, dist) -> bool:
    """Whether the wall-clock budget is spent; under DDP rank 0 decides for everyone."""
    if not budget_s or dist.world_size == 1:
        return bool(budget_s) and spent_s >= budget_s
    import torch.distributed as tdist

    flag = torch.tensor([1.0 if spent_s >= budget_s else 0.0])
    tdist.broadcast(flag, 0)
    return bool(flag.item())


def _loop(recipe, run_dir, dist, device, model, net, optimizer, scaler, streams, log, bar, params, step, best_val, best_step,
          spent_s=0.0):
    """Optimiser steps until ``train.steps`` (or the wall-clock budget); returns (step, best_val, best_step)."""
    t_cfg = recipe.train
    budget_s = t_cfg.max_minutes * 60.0
    t_window, samples_window = time.perf_counter(), 0
    t_last = t_window
    while step < t_cfg.steps:
        lr = lr_at(step, recipe)
        for g in optimizer.param_groups:
            g["lr"] = lr
        optimizer.zero_grad(set_to_none=True)
        sums = None  # [total, *terms] in the terms' order, averaged over micro-batches
        for micro in range(t_cfg.grad_accum):
            batch = _to(streams.next_batch(), device)
            sync = micro == t_cfg.grad_accum - 1 or dist.world_size == 1
            ctx = net.no_sync() if (not sync and hasattr(net, "no_sync")) else contextlib.nullcontext()
            with ctx:
                with autocast_for(recipe, device):
                    out = net(batch["current"], batch["desired"], batch.get("match_xy"), teacher_at(step, recipe))
                total, terms = recipe_loss(out, batch, recipe)
                scaler.scale(total / t_cfg.grad_accum).backward()
            values = torch.tensor([float(total.detach())] + [float(v.detach()) for v in terms.values()],
                                  dtype=torch.float64) / t_cfg.grad_accum
            sums = values if sums is None else sums + values
            samples_window += batch["label"].shape[0] * dist.world_size
        scaler.unscale_(optimizer)
        if recipe.optim.grad_clip > 0:
            grad_norm = float(torch.nn.utils.clip_grad_norm_(params, recipe.optim.grad_clip))
        else:
            grad_norm = float(torch.norm(torch.stack([p.grad.norm() for p in params if p.grad is not None])))
        scaler.step(optimizer)
        scaler.update()
        step += 1
        streams.after_step(step)
        now = time.perf_counter()
        spent_s, t_last = spent_s + (now - t_last), now
        stop = _budget_spent(spent_s, budget_s, dist)
        if dist.world_size > 1:
            import torch.distributed as tdist

            tdist.all_reduce(sums)
            sums /= dist.world_size
        last = step == t_cfg.steps or stop
        if step % t_cfg.log_every == 0 or last:
            row = {
                "step": step,
                "loss": float(sums[0]),
                **{key: float(v) for key, v in zip(terms, sums[1:])},
                "lr": lr,
                **({"teacher": teacher_at(step - 1, recipe)} if t_cfg.teacher_matches_steps else {}),
                "grad_norm": grad_norm,
                "samples_per_s": samples_window / max(now - t_window, 1e-9),
                "epoch": streams.epoch,
                "corrupt_shards_skipped": streams.corrupt_skipped,
                "source_samples": list(streams.source_samples),
            }
            if t_cfg.amp == "fp16":
                row["grad_scale"] = float(scaler.get_scale())
            log.write(row)
            bar.set_postfix(loss=f"{row['loss']:.3f}", lr=f"{lr:.2e}")
            t_window, samples_window = now, 0
        if t_cfg.val_every and (step % t_cfg.val_every == 0 or last):
            val = validation_loss(model, streams.val_iter, recipe, device)
            if val is not None:
                log.write({"step": step, **val})
                if best_val is None or val["val_loss"] < best_val:
                    best_val, best_step = val["val_loss"], step
        if step % t_cfg.checkpoint_every == 0 or last:
            if dist.main:
                state = _trainer_state(step, streams, best_val, best_step, spent_s, recipe)
                save_checkpoint(run_dir, step, model, optimizer, scaler, state)
                prune(run_dir, t_cfg.keep_last, best_step)
            if dist.world_size > 1:
                import torch.distributed as tdist

                tdist.barrier()
        bar.update(1)
        if stop:
            if dist.main:
                print(f"cnstrain fit: wall-clock budget of {t_cfg.max_minutes:g} min spent at step {step}")
            break
    return step, best_val, best_step


def configure_parser(p) -> None:
    p.add_argument("recipe", help="training recipe (TOML), e.g. recipes/train/tiny-P.toml")
    p.add_argument("--run-dir", default=None, help="run directory (default runs/NAME); an existing one resumes")
    add_set_argument(p)
    p.add_argument("--no-progress", action="store_true")


def _exit_on_sigterm() -> None:
    """SIGTERM (a scheduler's stop, or the DAgger test's) unwinds like Ctrl-C: the collectors
    started by this run are stopped on the way out. Checkpoints already written stay."""
    import signal
    import sys

    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))


def run(args) -> int:
    _exit_on_sigterm()
    recipe = load_train_recipe(args.recipe, args.set)
    run_dir = Path(args.run_dir) if args.run_dir else Path("runs") / recipe.name
    fit(recipe, run_dir, progress=not args.no_progress)
    return 0
