"""The base install (no extras) is the torch-free edge runtime: prove it in a fresh venv."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Run inside the fresh venv, from a directory outside the source tree, so only the installed
# package can be imported.
CHECK = textwrap.dedent('''
    import importlib.util, json, pathlib, sys
    import numpy as np
    import nerdf.runtime.cameras as cameras
    import nerdf.runtime.poses as poses
    import nerdf.runtime.pose_stats as pose_stats

    here = pathlib.Path.cwd()
    assert here not in pathlib.Path(poses.__file__).parents, poses.__file__
    assert "site-packages" in poses.__file__, poses.__file__
    # The repository folders install under nerdf.*, not as generic top-level modules.
    for name in ("runtime", "train", "export"):
        assert importlib.util.find_spec(name) is None, name

    cam = {"camera_to_world": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 4], [0, 0, 0, 1]],
           "fov_y": 60.0, "width": 32, "height": 24}
    path = here / "cam.json"
    path.write_text(json.dumps({"cameras": [cam, cam]}))
    cams = poses.load_poses(path)
    assert len(cams) == 2 and cams[0].width == 32
    rays_o, rays_d = cameras.camera_rays(cams[0])
    assert rays_o.shape == rays_d.shape == (32 * 24, 3) and np.all(np.isfinite(rays_d))
    dist = pose_stats.pose_distribution(np.stack([c.c2w for c in cams]), "forward")
    assert pose_stats.pose_risk(dist, cams[0].c2w) == 0.0

    banned = {"torch", "kornia", "nerdf.train", "nerdf.export"} & set(sys.modules)
    assert not banned, banned
    try:
        import torch  # noqa: F401
    except ImportError:
        pass
    else:
        raise AssertionError("torch is importable in the runtime-only venv")
    print("TORCH-FREE-OK")
''')


def _venv_python(venv: Path) -> Path:
    return venv / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


@pytest.mark.slow
def test_base_install_is_torch_free(tmp_path):
    # Build from a copy so the install leaves no build/ or egg-info in the working tree.
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        ".git", ".venv", "venv", "__pycache__", "*.egg-info", "build", "dist", ".pytest_cache",
        ".hypothesis", "runs", "out", "*.onnx", "*.pt"))
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    python = _venv_python(venv)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    # No --no-cache-dir: reuse the user's pip cache for numpy / onnxruntime / OpenImageIO.
    install = subprocess.run(
        [str(python), "-m", "pip", "install", "--disable-pip-version-check", str(src)],
        capture_output=True, text=True, timeout=900, env=env)
    assert install.returncode == 0, install.stdout[-3000:] + install.stderr[-3000:]
    work = tmp_path / "elsewhere"
    work.mkdir()
    run = subprocess.run([str(python), "-c", CHECK], cwd=work, capture_output=True, text=True,
                         timeout=120, env=env)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "TORCH-FREE-OK" in run.stdout
