"""cnsdata: build, check and look at datasets for CNSv2 image servoing (no torch needed).

Layers, lowest first; a module imports only from its own layer and the layers before it
(tests/cli/test_packaging.py checks every import, lazy ones included):

1. base, the modules at the top: ``errors``, ``fileio`` (atomic writes, hashes), ``config``
   (TOML recipes, ``--set``), ``png`` (the shards' and textures' encoder), ``storage`` (a
   dataset's root: a folder or an object-store prefix), ``objectcache`` (the local cache of
   store shards). They import nothing of cnsdata but each other and ``__version__``.
2. ``geometry/``: poses, intrinsics, PBVS, labels (docs/geometry.md); numpy only.
3. ``sim/``: the simulated world: mesh ``catalog``, ``textures``, ``scene`` assembly, pose
   ``sampling``, ``camera``, the seed scheme and drawing (``draw``), the pybullet ``render``er.
   ``control/``: what acts in a closed loop: the ``policy`` interface and the PBVS oracle,
   the OpenCV ``baselines``, the ``servo`` stepper. sim and control never import each other:
   the stepper is handed a renderer and policies see images.
4. ``dataset/``: data ``recipe``, MCAP ``shards``, ``manifest``, ``generate``, ``validate``,
   ``inspect``, ``preview`` and ``contact_sheet``, and ``dagger``'s torch-free half.
5. ``interop/``: other formats of a dataset's scenes (``usd``).

``cli`` (and ``__main__``) sits above them all and imports a command's module by name when
it runs. No module of cnsdata imports torch or cnstrain. docs/architecture.md has the picture.
"""

__version__ = "0.1.0"
