"""``cnstrain fit RECIPE``: recipe-driven, resumable, mixed-precision training.

The package, one idea a module:

=================  ==========================================================================
``trainer``        :class:`Trainer` (set-up, resume / init, the loop, checkpoints) and :func:`fit`
``schedule``       :func:`lr_at` (warm-up then cosine) and :func:`teacher_at`, pure in the step
``validation``     :func:`recipe_loss` and :func:`validation_loss` (also ``cnstrain val``)
``streams``        :class:`Streams`: a recipe's train and val batches for one rank
``runlog``         :class:`RunLog` (metrics.jsonl, TensorBoard), :func:`read_metrics`, plots
``start``          :func:`check_recipe` against the run's recipe.json, :func:`init_weights`
``collectors``     the DAgger collectors beside the trainer
``distributed``    :class:`Dist`, device choice, autocast
``cli``            the command line
=================  ==========================================================================

The names other code imports are re-exported here (``from cnstrain.train import fit``).
"""

from .cli import configure_parser, run
from .collectors import prepare_dagger, start_collectors, stop_collectors
from .distributed import Dist, autocast_for, init_distributed, pick_device
from .runlog import RunLog, plot_losses, read_metrics
from .schedule import lr_at, teacher_at
from .start import check_recipe, init_weights
from .streams import Streams
from .trainer import Trainer, fit, param_groups
from .validation import recipe_loss, validation_loss

__all__ = [
    "Dist", "RunLog", "Streams", "Trainer", "autocast_for", "check_recipe", "configure_parser", "fit", "init_distributed",
    "init_weights", "lr_at", "param_groups", "pick_device", "plot_losses", "prepare_dagger", "read_metrics",
    "recipe_loss", "run", "start_collectors", "stop_collectors", "teacher_at", "validation_loss",
]
