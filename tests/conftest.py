"""Shared fixtures: the tiny built-in scenes generated once per test session, and a folder a
child process cannot write. Builders that are not fixtures live in tests/helpers/, one module
per thing built (poses, datasets, students, ...); test modules import them as ``helpers.<name>``
(pytest puts tests/ on sys.path) and never import one another.

Two lanes (scripts/test.sh):
    bash scripts/test.sh           everything, as CI runs it (.ci/run)
    bash scripts/test.sh --fast    the tests not marked ``slow`` (pytest -m "not slow"): ~700
                                   tests in about 2 minutes on 2 cores, the edit-test loop

A test is marked slow (``@pytest.mark.slow``, or ``pytestmark = pytest.mark.slow`` for a whole
module) by measurement: whatever the fast lane's ``--durations`` shows at the top, until that
lane stays under ~2 minutes of test time.
"""

import os
import subprocess
import sys
from pathlib import Path

# One intra-op thread per test process: the suite's figures are not timings, and on a loaded
# 2-core machine two threads per process can run an order of magnitude slower.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest

from helpers.builtin_scenes import TINY
from helpers.subprocess_faults import ENV, obey_permissions


@pytest.fixture(scope="session")
def scene_cache(tmp_path_factory) -> Path:
    """A cache folder holding the tiny built-in scenes (the layout train.builtin expects)."""
    from nerdf.train import builtin, scenes

    cache = tmp_path_factory.mktemp("scenes")
    for rig in ("forward", "orbit"):
        folder = builtin.builtin_dir(cache, rig, TINY["n_views"], TINY["width"], TINY["height"],
                                     TINY["seed"])
        scenes.make_scene(folder, rig=rig, n_views=TINY["n_views"], width=TINY["width"],
                          height=TINY["height"], seed=TINY["seed"], n_samples=TINY["n_samples"])
    return cache


@pytest.fixture(scope="session")
def tiny_forward(scene_cache):
    """(dataset, analytic teacher) of the tiny forward-facing built-in scene."""
    from nerdf.train.builtin import load_builtin

    return load_builtin("builtin:forward", scene_cache, TINY["n_views"], TINY["width"],
                        TINY["height"], TINY["seed"], log=lambda m: None)


@pytest.fixture
def unwritable(tmp_path) -> Path:
    """A folder (mode 0555) that the children started with ``obey_permissions`` cannot write."""
    folder = tmp_path / "readonly"
    folder.mkdir()
    (folder / "earlier.txt").write_text("an earlier output\n")
    folder.chmod(0o555)
    try:
        probe = subprocess.run([sys.executable, "-c", f"open({str(folder / 'p')!r}, 'w')"],
                               capture_output=True, preexec_fn=obey_permissions, env=ENV)
    except subprocess.SubprocessError as err:
        folder.chmod(0o755)
        pytest.skip(f"cannot drop root's override of file modes here ({err})")
    if probe.returncode == 0:
        folder.chmod(0o755)
        pytest.skip("this user can write into a mode-0555 folder")
    yield folder
    folder.chmod(0o755)
