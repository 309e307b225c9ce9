"""python -m nerdf.bench.slab_reads: every form of a frame's slab read computes the same bilinear
read in real onnxruntime sessions, on a tiny synthetic frame."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from nerdf.bench.slab_reads import FORMS, quad_rows, reference_read, synthetic_frame, time_forms

TINY = dict(frame_size=(24, 16), slabs=5, texels=12, k=3)


def test_the_synthetic_frame_reads_k_ascending_slabs_inside_the_table():
    frame = synthetic_frame(24, 16, slabs=5, texels=12, k=3)
    n = frame["n"].reshape(-1, 3)
    assert n.shape[0] == 24 * 16
    assert np.all(np.diff(n, axis=1) == 1) and n.min() >= 0 and n.max() < 5
    for a in ("x", "y"):
        assert frame[a].dtype == np.float32 and 0 <= frame[a].min() and frame[a].max() <= 11
    # the 16 pixels of a 4 x 4 block share their slabs (the block's top K)
    block = frame["n"].reshape(16, 24, 3)[:4, :4, 0]
    assert np.all(block == block[0, 0])


def test_a_quad_row_holds_its_texel_and_the_three_after_it():
    table = np.arange(2 * 4 * 4 * 4, dtype=np.float32).reshape(-1, 4)
    quads = quad_rows(table, texels=4)
    r = 5                                                     # slab 0, row 1, column 1
    for tap, offset in enumerate((0, 1, 4, 5)):
        np.testing.assert_array_equal(quads[r, tap::4], table[r + offset])
    assert np.all(quads[-1, 1:4] == 0)                        # past the end: zeros


def test_every_form_matches_the_reference_read():
    result = time_forms(**TINY, repeats=1)
    assert set(result["forms"]) == set(FORMS)
    assert result["reads"] == 24 * 16 * 3
    for form, row in result["forms"].items():
        assert row["ms"] > 0, form
        if form != "mpi":
            assert row["max_error"] < 1e-4, form
            assert row["ns_per_read"] == pytest.approx(row["ms"] * 1e6 / result["reads"])
    assert "vs_taps" not in result["forms"]["taps"]
    assert result["cpu"]["cpu_flags"].keys() >= {"avx2", "amx", "avx512_vnni"}


def test_the_reference_is_exact_at_the_texels():
    frame = synthetic_frame(8, 8, slabs=2, texels=6, k=1)
    frame["x"] = np.full_like(frame["x"], 2.0)
    frame["y"] = np.full_like(frame["y"], 3.0)
    out = reference_read(frame, texels=6)
    rows = frame["n"] * 36 + 3 * 6 + 2
    np.testing.assert_allclose(out, frame["table"][rows].T, atol=1e-6)


@pytest.mark.parametrize("args, message", [
    (["--k", "9", "--slabs", "4"], "--k"),
    (["--texels", "1"], "--texels"),
    (["--forms", "taps,fast"], "--forms"),
    (["--frame-size", "wide"], "--frame-size"),
    (["--repeats", "0"], "--repeats"),
])
def test_command_line_refuses_bad_input(args, message):
    bad = subprocess.run([sys.executable, "-m", "nerdf.bench.slab_reads", "--frame-size", "16x8",
                          "--slabs", "4", "--texels", "8", "--k", "2", *args],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0
    assert message in bad.stderr and "Traceback" not in bad.stderr


def test_command_line_prints_json():
    ok = subprocess.run([sys.executable, "-m", "nerdf.bench.slab_reads", "--frame-size", "16x8",
                         "--slabs", "4", "--texels", "8", "--k", "2", "--forms", "taps,quads",
                         "--repeats", "1", "--threads", "1"],
                        capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    result = json.loads(ok.stdout)
    assert set(result["forms"]) == {"taps", "quads"} and result["k"] == 2
