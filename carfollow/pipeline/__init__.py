"""The pipeline's stages (paper sections 5-6): the data, the calibration sweeps, validation, the
reference rows, adaptivity. :mod:`carfollow.reproduce` runs them in order."""
