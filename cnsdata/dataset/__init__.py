"""Datasets: the data recipe, MCAP shards and the manifest, generating, validating,
inspecting and previewing, DAgger's torch-free half. Imports base, geometry, sim and
control (see :mod:`cnsdata`)."""
