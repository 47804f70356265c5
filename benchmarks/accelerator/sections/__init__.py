"""One module a section, in run order; each ``section_NAME(run, sec)`` fills ``sec.results``
and returns its status. ``CHILDREN``: the functions that run in child processes."""

from .ddp import child_ddp, section_ddp
from .datagen import child_datagen, section_datagen
from .egl import child_egl_ground, child_egl_probe, section_egl
from .env import section_env
from .estimate import section_estimate
from .fit import section_fit
from .inference import section_inference
from .render import child_scenes, section_render
from .train import section_train

SECTION_FUNCS = {"env": section_env, "egl": section_egl, "render": section_render, "train": section_train,
                 "inference": section_inference, "fit": section_fit, "ddp": section_ddp, "datagen": section_datagen,
                 "estimate": section_estimate}

CHILDREN = {"egl_probe": child_egl_probe, "egl_ground": child_egl_ground, "scenes": child_scenes,
            "datagen": child_datagen, "ddp": child_ddp}
