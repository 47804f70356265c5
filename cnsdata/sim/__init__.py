"""The simulated world: catalogs, textures, scenes, pose sampling, the camera, drawing and
rendering (pybullet). Imports base and geometry only (see :mod:`cnsdata`)."""
