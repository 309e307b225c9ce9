"""Time onnxruntime's CPU provider against the OpenVINO provider on an exported NeRDF graph.

onnxruntime-openvino replaces the plain onnxruntime package, so it lives in its own venv:

    python3 -m venv /tmp/ov && /tmp/ov/bin/pip install onnxruntime-openvino numpy
    NERDF_FP32=scene.onnx NERDF_INT8=scene.int8.onnx /tmp/ov/bin/python bench/openvino_check.py [out.json]

Single-threaded, best of 3 after one warm-up, variants interleaved, on a 252x189 forward-facing
frame; rgb is compared with the CPU provider's fp32 output.
"""
import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
import numpy as np
import onnxruntime as ort

from nerdf.runtime import cpu
from nerdf.runtime.files import write_text_atomic

FP32 = os.environ.get("NERDF_FP32", "scene.onnx")
INT8 = os.environ.get("NERDF_INT8", "scene.int8.onnx")
W, H, F = 252, 189, 200.0
CHUNK = 8192
REPS = 3


def rays():
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32), indexing="xy")
    d = np.stack([(u + 0.5 - W / 2) / F, -(v + 0.5 - H / 2) / F, -np.ones_like(u)], -1).reshape(-1, 3)
    o = np.zeros_like(d)
    return o.astype(np.float32), d.astype(np.float32)


OV_THREADS = {"device_type": "CPU", "num_of_threads": "1", "num_streams": "1"}
VARIANTS = [
    ("a_cpu_fp32", FP32, "CPUExecutionProvider", {}),
    ("b_cpu_int8", INT8, "CPUExecutionProvider", {}),
    ("c_ov_fp32", FP32, "OpenVINOExecutionProvider", dict(OV_THREADS, precision="FP32")),
    ("d_ov_accuracy", FP32, "OpenVINOExecutionProvider", dict(OV_THREADS, precision="ACCURACY")),
    ("d2_ov_bf16_hint", FP32, "OpenVINOExecutionProvider",
     dict(OV_THREADS, load_config=json.dumps({"CPU": {"INFERENCE_PRECISION_HINT": "bf16"}}))),
    ("e_ov_int8", INT8, "OpenVINOExecutionProvider", dict(OV_THREADS, precision="FP32")),
]
# bf16 hint on a CPU without avx512_bf16/amx is emulated and ~100x slower (256 rays took 2.3 s in a
# probe, a full frame would take minutes), so it is only probed on a subset and extrapolated.
PROBE_ONLY = {"d2_ov_bf16_hint"}
PROBE_RAYS = 512


def sess_opts(no_fallback=False):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.log_severity_level = 3
    if no_fallback:
        so.add_session_config_entry("session.disable_cpu_ep_fallback", "1")
    return so


def make(path, ep, opts):
    providers = [(ep, opts)] if ep == "CPUExecutionProvider" else [(ep, opts), "CPUExecutionProvider"]
    return ort.InferenceSession(path, sess_opts(), providers=providers)


def frame(sess, o, d):
    outs = {"rgb": [], "depth": [], "opacity": []}
    names = [x.name for x in sess.get_outputs()]
    for i in range(0, o.shape[0], CHUNK):
        res = sess.run(names, {"rays_o": o[i:i + CHUNK], "rays_d": d[i:i + CHUNK]})
        for n, r in zip(names, res):
            outs[n].append(r)
    return {k: np.concatenate(v, 0) for k, v in outs.items() if v}


def header(o):
    """The run's description: onnxruntime, its providers, the frame, the CPU, the load at the start;
    "variants" is filled in by set_up."""
    res = {"onnxruntime_version": ort.__version__, "available_providers": ort.get_available_providers(),
           "n_rays": int(o.shape[0]), "chunk": CHUNK, "reps": REPS, "cpu_flags": cpu.cpu_flags(),
           "cpu_model": cpu.cpu_model(), "variants": {}}
    try:
        res["loadavg_start"] = os.getloadavg()
    except OSError:
        pass
    return res


def all_on_provider(v, path, ep, opts):
    """Records in ``v`` whether ``ep`` took the whole graph (a session that may not fall back to the
    CPU provider fails if any node would); returns nothing."""
    try:
        so = sess_opts(no_fallback=True)
        ort.InferenceSession(path, so, providers=[(ep, opts)])
        v["all_nodes_on_openvino"] = True
    except Exception as e:  # noqa
        v["all_nodes_on_openvino"] = False
        v["fallback_check_error"] = str(e).splitlines()[0][:300]


def probe(name, s, v, o, d):
    """Times PROBE_RAYS rays of a variant too slow for whole frames, into ``v`` (the rgb kept for
    compare); returns nothing."""
    n = PROBE_RAYS
    feed = {"rays_o": o[:n], "rays_d": d[:n]}
    s.run(None, feed)  # warm-up
    t0 = time.perf_counter()
    r = s.run(["rgb"], feed)[0]
    dt = time.perf_counter() - t0
    v["probe_rays"] = n
    v["probe_s"] = round(dt, 3)
    v["extrapolated_s_per_frame"] = round(dt * o.shape[0] / n, 1)
    v["probe_rgb"] = r
    print(name, "probe", v["probe_s"], "s for", n, "rays", flush=True)


def set_up(res, o, d):
    """(sessions, warm-up outputs) of the variants to time, each keyed by variant; every variant's
    setup (or its error, or its probe) recorded under res["variants"]."""
    sessions, outputs = {}, {}
    for name, path, ep, opts in VARIANTS:
        v = res["variants"][name] = {"model": os.path.basename(path), "provider": ep, "provider_options": opts}
        try:
            t0 = time.perf_counter()
            s = make(path, ep, opts)
            v["session_create_s"] = round(time.perf_counter() - t0, 3)
            v["session_providers"] = s.get_providers()
            if ep != "CPUExecutionProvider":
                all_on_provider(v, path, ep, opts)
            if name in PROBE_ONLY:
                probe(name, s, v, o, d)
                continue
            t0 = time.perf_counter()
            outputs[name] = frame(s, o, d)  # warm-up
            v["warmup_s"] = round(time.perf_counter() - t0, 3)
            v["times_s"] = []
            sessions[name] = s
        except Exception as e:  # noqa
            v["error"] = " ".join(str(e).split())[:500]
            print(name, "ERROR", v["error"], flush=True)
        print("setup", name, "done", flush=True)
    return sessions, outputs


def time_frames(res, sessions, o, d):
    """Times REPS whole frames of every session, interleaved, into res["variants"]; returns nothing."""
    for rep in range(REPS):
        for name in list(sessions):
            t0 = time.perf_counter()
            frame(sessions[name], o, d)
            dt = time.perf_counter() - t0
            res["variants"][name]["times_s"].append(round(dt, 4))
            print(f"rep {rep} {name}: {dt:.3f}s", flush=True)


def compare(res, sessions, outputs):
    """Adds each variant's best time, speed-up and output differences against the CPU provider's
    fp32 to res["variants"]; returns nothing."""
    ref = outputs.get("a_cpu_fp32")
    base = min(res["variants"]["a_cpu_fp32"]["times_s"]) if "a_cpu_fp32" in sessions else None
    for name, v in res["variants"].items():
        if "probe_rgb" in v:
            pr = v.pop("probe_rgb")
            if ref is not None:
                v["rgb_max_abs_diff_on_probe_rays"] = float(np.abs(pr.astype(np.float64) - ref["rgb"][:len(pr)]).max())
                v["valid_fp32_result(rgb_diff<=1e-3)"] = v["rgb_max_abs_diff_on_probe_rays"] <= 1e-3
            if base:
                v["speedup_vs_cpu_fp32_extrapolated"] = round(base / v["extrapolated_s_per_frame"], 4)
        if name not in sessions:
            continue
        v["best_s_per_frame"] = min(v["times_s"])
        if base:
            v["speedup_vs_cpu_fp32"] = round(base / v["best_s_per_frame"], 3)
        if ref is not None:
            for k in ("rgb", "depth", "opacity"):
                if k in outputs[name]:
                    v[f"{k}_max_abs_diff"] = float(np.abs(outputs[name][k].astype(np.float64) - ref[k]).max())
            v["valid_fp32_result(rgb_diff<=1e-3)"] = v["rgb_max_abs_diff"] <= 1e-3


def print_summary(res):
    """Prints one line a variant: its error, its probe or its best frame time; returns nothing."""
    for name, v in res["variants"].items():
        if "error" in v:
            print(f"{name:18s} ERROR {v['error']}")
        elif "probe_s" in v:
            print(f"{name:18s} probe {v['probe_s']}s/{v['probe_rays']} rays -> ~{v['extrapolated_s_per_frame']}s/frame  "
                  f"rgb_diff {v.get('rgb_max_abs_diff_on_probe_rays', float('nan')):.3g}  "
                  f"all_on_ov={v.get('all_nodes_on_openvino', '-')}")
        else:
            print(f"{name:18s} best {v['best_s_per_frame']:.3f}s  x{v.get('speedup_vs_cpu_fp32')}  "
                  f"rgb_diff {v.get('rgb_max_abs_diff'):.3g}  all_on_ov={v.get('all_nodes_on_openvino', '-')}")


def main(argv: list[str] | None = None) -> None:
    """Sets up, times and compares every variant, writes the JSON and prints the summary; returns
    nothing."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", nargs="?", default="openvino_check.json",
                        help="JSON file to write (default openvino_check.json); the models come "
                             "from NERDF_FP32 and NERDF_INT8")
    out_path = parser.parse_args(argv).out
    o, d = rays()
    res = header(o)
    sessions, outputs = set_up(res, o, d)
    time_frames(res, sessions, o, d)
    compare(res, sessions, outputs)
    try:
        res["loadavg_end"] = os.getloadavg()
    except OSError:
        pass
    write_text_atomic(out_path, json.dumps(res, indent=1))
    print_summary(res)


if __name__ == "__main__":
    main()
