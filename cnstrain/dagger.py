"""``cnstrain dagger --run RUN --out DIR``: DAgger shards from rolling out a training run's policy
(or an exported policy folder's: a DAgger round on a finished policy, as its card runs it).

The policy half of DAgger (the torch-free half, settings, episode draws, expert labels, shards
and manifest, is :mod:`cnsdata.dataset.dagger`). Each collector worker w runs episodes n = 0, 1, 2, ...
(drawn by :meth:`cnsdata.dataset.dagger.DaggerWorld.start`). At every step the current image is
rendered and becomes a sample (both images, K, d*, poses, the expert's normalised label and
the episode fields); then the camera moves (:class:`cnsdata.control.servo.ServoCamera`, the
benchmark's stepper, with ``[dagger]`` gain and dt) by the mix
``beta * v_expert + (1 - beta) * v_policy``, except that the expert takes over on abnormal
poses. Episodes end on convergence, on a blank current image (the camera sees nothing), on a
non-finite pose, or at the step limit.

``beta`` follows a schedule in the training step of the checkpoint in use (recorded per
sample). Before each shard the worker loads the run's latest complete checkpoint if a newer
one appeared. ``cnstrain fit`` with ``[dagger] enabled`` starts this command beside the
trainer.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from pathlib import Path

import numpy as np

from cnsdata.control.servo import ServoCamera
from cnsdata.dataset.dagger import DaggerSettings, DaggerWorld, collect_shards, configure_parser, load_dagger_recipe
from cnsdata.dataset.recipe import DataRecipe
from cnsdata.errors import UserError
from cnsdata.sim import sampling
from cnsdata.storage import open_root, parse_storage_options

__all__ = ["PolicyRollouts", "collect", "configure_parser", "run"]


class PolicyRollouts:
    """One worker's policy half: the run's latest checkpoint acting in a :class:`DaggerWorld`
    (a :class:`cnsdata.dataset.dagger.Rollouts`)."""

    def __init__(self, run_dir: Path, recipe: DataRecipe, settings: DaggerSettings, worker: int):
        self.run_dir, self.settings = Path(run_dir), settings
        self.folder = is_policy_folder(self.run_dir)  # an exported policy: loaded once
        self.world = DaggerWorld(recipe, settings, worker)
        self.renderer_name = self.world.renderer.name
        self.policy = None
        self.checkpoint_step = -1

    def close(self):
        self.world.close()

    def refresh_policy(self, wait_s: float = 600.0) -> None:
        """Load the latest complete checkpoint if it is newer than the one in use (waits for
        the first one); an exported policy folder (:func:`is_policy_folder`) is loaded once, as
        ``cnstrain eval`` loads it (its card's arrival threshold and confidence gate), its
        card's training step standing for the checkpoint's."""
        from .checkpoint import latest_checkpoint, step_of
        from .policy import NeuralPolicy

        if self.folder:
            if self.policy is None:
                import torch

                torch.set_num_threads(1)
                self.policy = NeuralPolicy.from_checkpoint(self.run_dir)
                self.checkpoint_step = policy_step(self.run_dir)
            return
        deadline = time.time() + wait_s
        while True:
            ckpt = latest_checkpoint(self.run_dir)
            if ckpt is not None:
                break
            if self.policy is not None:
                return
            if time.time() > deadline:
                raise UserError("no complete checkpoint appeared", self.run_dir)
            time.sleep(0.5)
        step = step_of(ckpt)
        if step > self.checkpoint_step:
            if self.policy is None:
                import torch

                # One intra-op thread: the collector shares the machine with the trainer, and
                # two thread pools spinning on the same cores slow both down severalfold.
                torch.set_num_threads(1)
            try:
                self.policy = NeuralPolicy.from_checkpoint(ckpt)
            except UserError:
                if self.policy is None:
                    raise
                return  # pruned while loading: keep the current one
            self.checkpoint_step = step

    def episode(self, n: int, first_index: int, writer) -> int:
        """Run episode n; add its samples to ``writer``; returns the number of samples."""
        w, st = self.world, self.settings
        start = w.start(n)
        if start is None:
            return 0
        writer.add_scene(start.spec.scene_id, start.spec.to_dict())
        store_depth = w.recipe.output.store_depth
        camera = ServoCamera(w.renderer, start.spec, start.K, start.T_world_cur, st.gain, st.dt)
        beta = st.beta(self.checkpoint_step)
        count = 0
        for step in range(st.max_steps):
            T_cur = camera.T
            cur = camera.view(depth=store_depth)
            if sampling.is_blank(cur.rgb):
                break  # the camera sees nothing (against a surface, or past the scene): no sample, episode over
            expert = w.relabel(start, T_cur, cur.rgb)
            if expert.abnormal:
                v, expert_acted = expert.v_expert, True
            else:
                v_policy = self.policy.act(expert.observation)
                v, expert_acted = beta * expert.v_expert + (1.0 - beta) * v_policy, beta >= 1.0
            fields = {"episode": start.eid, "step": step, "beta": beta, "expert_acted": bool(expert_acted),
                      "checkpoint_step": int(self.checkpoint_step), "worker": w.worker}
            writer.add(w.sample(start, first_index + count, T_cur, cur, expert.label, fields))
            count += 1
            if w.converged(start, T_cur):
                break
            if not np.all(np.isfinite(camera.move(v))):
                break
        return count


def is_policy_folder(path: Path) -> bool:
    """Whether ``path`` is an exported policy (``cnstrain export``: model.safetensors beside
    card.json) rather than a training run: a DAgger round on a finished policy."""
    path = Path(path)
    return (path / "model.safetensors").is_file() and (path / "card.json").is_file() and not (path / "checkpoints").is_dir()


def policy_step(path: Path) -> int:
    """The training step an exported policy's weights came from (its card's ``step``; 0 if
    the card has none): what the beta schedule reads."""
    import json

    card = Path(path) / "card.json"
    try:
        step = json.loads(card.read_text()).get("step", 0)
    except (OSError, ValueError) as e:
        raise UserError(f"unreadable policy card: {e}", card) from e
    return int(step) if isinstance(step, int) and not isinstance(step, bool) and step >= 0 else 0


def collect(run_dir, out_dir, recipe: DataRecipe, settings: DaggerSettings, worker: int = 0, episodes: int = 0,
            stop_after_s: float = 0.0, quiet: bool = False) -> int:
    """Worker ``worker``'s loop (:func:`cnsdata.dataset.dagger.collect_shards` with this run's
    policy): episodes until ``episodes`` (0: no limit) or ``stop_after_s``. Resumes after the
    shards it already wrote. Returns the samples written."""
    rollouts = PolicyRollouts(Path(run_dir), recipe, settings, worker)
    log = None if quiet else (lambda line: print(f"cnstrain dagger: {line}", flush=True))
    try:
        return collect_shards(out_dir, recipe, settings, worker, rollouts, episodes, stop_after_s, log)
    finally:
        rollouts.close()


def _collect_star(a):
    return collect(*a)


def run(args) -> int:
    recipe, settings = load_dagger_recipe(args.recipe, args.set)
    if args.workers < 1:
        raise UserError("--workers must be at least 1")
    if not Path(args.run).is_dir():
        raise UserError("no such run directory or policy folder", args.run)
    out = open_root(args.out, parse_storage_options(args.storage_option))
    jobs = [(args.run, out, recipe, settings, w, args.episodes, args.seconds) for w in range(args.workers)]
    if args.workers == 1:
        total = collect(*jobs[0])
    else:
        from cnsdata.sim._pybullet import quiet_worker

        with mp.get_context("spawn").Pool(args.workers, initializer=quiet_worker) as pool:
            total = sum(pool.map(_collect_star, jobs))
    print(f"cnstrain dagger: {total} samples written to {args.out}")
    return 0
