"""A static web bundle of a model: the viewer page rendering the graph in the browser.

    nerdf-export CKPT --web DIR               (after the export, from its scene.onnx)
    python -m nerdf.export.web_bundle MODEL.onnx DIR

DIR then holds everything a static web server needs, nothing fetched from elsewhere:

    index.html, viewer.js, viewer.css   the viewer page (runtime/web/) in "client" mode
    viewer.json                         runtime/viewer.py: viewer_document (camera, pose
                                        statistics, camera path, frame model factor)
    scene.onnx                          the graph, unchanged
    ort.min.mjs, ort-wasm-simd-threaded.jsep.{mjs,wasm}
                                        onnxruntime-web ORT_WEB_VERSION (WASM, and WebGPU where
                                        the browser has an adapter), from the npm registry's
                                        tarball, its sha512 integrity checked
    bundle.json, README.txt             what is in the bundle and how to host it

The tarball is downloaded once into $NERDF_CACHE (default ~/.cache/nerdf)/onnxruntime-web/.
WebAssembly threads need cross-origin isolation: serve DIR with
``python -m nerdf.runtime.viewer DIR`` (or any server sending COOP same-origin and COEP
require-corp); without the headers the page still renders, on one thread.

Frame models (upsample > 1) render in the page (the whole low-resolution ray map per frame).
Frame-to-frame reuse (nerdf-serve's ?session=, nerdf-render --reuse) is not done in the page:
every frame is evaluated whole. fp16 graphs are refused (WASM runs fp32 and int8).
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import io
import json
import os
import shutil
import sys
import tarfile
import urllib.request
from pathlib import Path
from typing import Any

from nerdf.runtime.files import atomic_write, build_folder

ORT_WEB_VERSION = "1.31.1"
ORT_WEB_URL = (f"https://registry.npmjs.org/onnxruntime-web/-/onnxruntime-web-"
               f"{ORT_WEB_VERSION}.tgz")
# The registry's "dist.integrity" of that tarball (npm view onnxruntime-web@1.31.1 dist.integrity)
ORT_WEB_INTEGRITY = ("sha512-5GeH+bWQ+HxM10z7erGlsWqryrwMbSvm/1tkIsKTT48g0fI19VXVVC435t4t7VsPdSQ"
                     "eS7NmuZPXrQ73k82URw==")
# ort.min.mjs is the WASM + WebGPU build; it loads the JSEP WebAssembly module beside it.
ORT_WEB_FILES = ("ort.min.mjs", "ort-wasm-simd-threaded.jsep.mjs",
                 "ort-wasm-simd-threaded.jsep.wasm")
PAGE_FILES = ("index.html", "viewer.js", "viewer.css")
MODEL_NAME = "scene.onnx"
BUNDLE_FORMAT = 1
DOWNLOAD_TIMEOUT_S = 120.0


class BundleError(ValueError):
    """A web bundle cannot be written (download, integrity, folder, a model the page refuses)."""


def cache_dir() -> Path:
    """$NERDF_CACHE, else ~/.cache/nerdf."""
    return Path(os.environ.get("NERDF_CACHE") or Path.home() / ".cache" / "nerdf")


def integrity_of(data: bytes) -> str:
    """npm's Subresource-Integrity string of ``data`` (sha512, base64)."""
    return "sha512-" + base64.b64encode(hashlib.sha512(data).digest()).decode("ascii")


def ort_web_tarball(cache: Path | None = None, download: bool = True) -> Path:
    """The onnxruntime-web tarball in the cache, downloaded (and its integrity checked) when
    missing or corrupt; BundleError when it cannot be had."""
    folder = (cache or cache_dir()) / "onnxruntime-web"
    path = folder / f"onnxruntime-web-{ORT_WEB_VERSION}.tgz"
    if path.is_file() and integrity_of(path.read_bytes()) == ORT_WEB_INTEGRITY:
        return path
    if not download:
        raise BundleError(f"{path}: onnxruntime-web {ORT_WEB_VERSION} is not in the cache")
    try:
        with urllib.request.urlopen(ORT_WEB_URL, timeout=DOWNLOAD_TIMEOUT_S) as resp:
            data = resp.read()
    except OSError as err:
        raise BundleError(f"cannot download onnxruntime-web {ORT_WEB_VERSION} from {ORT_WEB_URL} "
                          f"({err}); put the tarball at {path} to work offline") from None
    got = integrity_of(data)
    if got != ORT_WEB_INTEGRITY:
        raise BundleError(f"{ORT_WEB_URL}: integrity {got[:30]}... is not the pinned "
                          f"{ORT_WEB_INTEGRITY[:30]}...; refusing it")
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(data), suffix=".part")
    return path


def ort_web_files(tarball: Path) -> dict[str, bytes]:
    """ORT_WEB_FILES read from the tarball's dist/, and its package.json."""
    data = tarball.read_bytes()
    if integrity_of(data) != ORT_WEB_INTEGRITY:
        raise BundleError(f"{tarball}: integrity does not match onnxruntime-web "
                          f"{ORT_WEB_VERSION}'s")
    wanted = {f"package/dist/{name}": name for name in ORT_WEB_FILES}
    wanted["package/package.json"] = "package.json"
    out: dict[str, bytes] = {}
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
        for member in tar.getmembers():
            if member.name in wanted and member.isfile():
                out[wanted[member.name]] = tar.extractfile(member).read()
    missing = sorted(set(wanted.values()) - set(out))
    if missing:
        raise BundleError(f"{tarball}: lacks {', '.join(missing)}")
    return out


def refusal(metadata: dict[str, Any]) -> str | None:
    """Why the page cannot render a model (None: it can)."""
    if metadata.get("precision") == "fp16":
        return ("an fp16 graph (for GPU providers) does not run on onnxruntime-web's WASM "
                "provider; export fp32 (--precision fp32) or int8 for the web bundle")
    return None


def check_folder(folder: Path) -> None:
    """The bundle's folder: new, empty, or an earlier bundle (overwritten); anything else is
    refused so that --web never mixes its files into someone's folder."""
    if folder.exists() and not folder.is_dir():
        raise BundleError(f"{folder}: exists and is not a folder")
    if folder.is_dir() and any(folder.iterdir()) and not (folder / "bundle.json").is_file():
        raise BundleError(f"{folder}: not empty and not a nerdf web bundle; choose a new folder")


def _readme(model_name: str) -> str:
    return (f"nerdf web bundle: the viewer renders {model_name} in the browser with "
            f"onnxruntime-web {ORT_WEB_VERSION}.\n\n"
            "Host this folder on any static web server. WebAssembly threads need the headers\n"
            "  Cross-Origin-Opener-Policy: same-origin\n"
            "  Cross-Origin-Embedder-Policy: require-corp\n"
            "(without them the page renders on one thread). Locally:\n"
            "  python -m nerdf.runtime.viewer . --port 8000   # then open http://127.0.0.1:8000/\n"
            "Opening index.html as a file:// URL does not work (browsers block module scripts and "
            "fetch there).\n")


def write_bundle(model_path: str | Path, folder: str | Path, cache: Path | None = None
                 ) -> dict[str, Any]:
    """Write the static bundle of ``model_path`` into ``folder``; -> a report (folder, files and
    their sizes, total MB, onnxruntime-web version, frame model factor)."""
    from nerdf.runtime.model import NerdfModel
    from nerdf.runtime.viewer import WEB_DIR, document_bytes

    model_path, folder = Path(model_path), Path(folder)
    check_folder(folder)
    model = NerdfModel.open(model_path, threads=1)
    why = refusal(model.metadata)
    if why:
        raise BundleError(f"{model_path}: the web bundle refuses this model: {why}")
    files = ort_web_files(ort_web_tarball(cache))
    package = json.loads(files.pop("package.json"))
    page = {name: (WEB_DIR / name).read_bytes() for name in PAGE_FILES}
    html = page["index.html"].decode("utf-8")
    marker = '<meta name="nerdf-mode" content="server">'
    if marker not in html:
        raise BundleError(f"{WEB_DIR / 'index.html'}: lacks {marker}")
    page["index.html"] = html.replace(marker, marker.replace("server", "client")).encode("utf-8")
    files.update(page)
    files["viewer.json"] = document_bytes(model)
    manifest = {"nerdf_web_bundle": BUNDLE_FORMAT, "model": MODEL_NAME,
                "source_model": model_path.name, "upsample": model.upsample,
                "onnxruntime_web": {"version": package.get("version"),
                                    "license": package.get("license"), "url": ORT_WEB_URL,
                                    "integrity": ORT_WEB_INTEGRITY,
                                    "files": list(ORT_WEB_FILES)},
                "reuse": False}
    files["bundle.json"] = (json.dumps(manifest, indent=1) + "\n").encode("utf-8")
    files["README.txt"] = _readme(model_path.name).encode("utf-8")

    def build(tmp: Path) -> None:   # all or nothing: an earlier bundle stays until this is whole
        for name, data in files.items():
            (tmp / name).write_bytes(data)
        shutil.copyfile(model_path, tmp / MODEL_NAME)   # before the earlier folder goes

    build_folder(folder, build)
    sizes = {p.name: p.stat().st_size for p in sorted(folder.iterdir()) if p.is_file()}
    return {"folder": str(folder), "files": sizes,
            "size_mb": sum(sizes.values()) / 1e6, "onnxruntime_web": ORT_WEB_VERSION,
            "upsample": model.upsample}


def format_report(report: dict[str, Any]) -> str:
    return (f"  web bundle: {report['folder']} ({report['size_mb']:.1f} MB: the viewer, "
            f"{MODEL_NAME}, onnxruntime-web {report['onnxruntime_web']}); serve it with "
            f"python -m nerdf.runtime.viewer {report['folder']}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m nerdf.export.web_bundle",
                                description="Write the static web bundle of a nerdf model.")
    p.add_argument("model", help="model file (scene.onnx written by nerdf-export)")
    p.add_argument("folder", help="the bundle folder to write")
    args = p.parse_args(argv)
    try:
        report = write_bundle(args.model, args.folder)
    except (BundleError, ValueError, OSError) as err:
        print(f"web_bundle: {err}", file=sys.stderr)
        return 2
    print(format_report(report).strip())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
