"""The size of the tiny built-in scenes the suite trains on: ``TINY`` (10 views of 32x24 pixels,
seed 0, 256 samples a ray for the analytic teacher). tests/conftest.py generates them once a
session (the ``scene_cache`` fixture); tests that name a built-in scene on a command line pass
the same numbers so that it is found in that cache."""

TINY = {"n_views": 10, "width": 32, "height": 24, "seed": 0, "n_samples": 256}
