#!/usr/bin/env bash
# Build the edge image for real and run it: no Docker engine and no registry of base images here,
# so the base image is Debian bookworm from debootstrap (plus the Python the Dockerfile expects),
# imported into podman; podman builds the Dockerfile (chroot isolation) and buildah runs the
# image's contents (the sandbox refuses `podman run`).
#
#   sudo apt-get install -y podman buildah debootstrap      # once
#   bash scripts/container_check.sh [OUTDIR]                 # default runs/container
#
# Checks, in the built image: nerdf-serve starts with the image's ENTRYPOINT (port appended, as
# `docker run IMAGE --port N` would), the image's own HEALTHCHECK command passes, a POST /render
# returns the same bytes as nerdf-render of the same pose inside the image, GET / serves the
# viewer page, and the image size.
# Writes OUTDIR/container_check.json; exits non-zero on any failed check.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/container}
BASE=${NERDF_BASE_IMAGE:-localhost/nerdf-python:3.11-bookworm}
IMAGE=localhost/nerdf-serve:check
PY=${PYTHON:-.venv/bin/python}
mkdir -p "$OUT/model"
for tool in podman buildah; do
    command -v "$tool" >/dev/null || { echo "container_check: $tool is not installed" >&2; exit 2; }
done
t0=$(date +%s)

if ! podman image exists "$BASE"; then
    command -v debootstrap >/dev/null || { echo "container_check: debootstrap is needed" >&2; exit 2; }
    root=$(mktemp -d)
    echo "container_check: debootstrap bookworm into $root" >&2
    debootstrap --variant=minbase --include=python3,python3-venv,python-is-python3,ca-certificates \
        bookworm "$root" http://deb.debian.org/debian >/dev/null
    tar -C "$root" -c . | podman import - "$BASE" >/dev/null
    rm -rf "$root"
fi
t_base=$(date +%s)

# The build machine's pip configuration (local wheel folders, the certificate bundle) is lent to
# the build's RUN steps where it exists; the image itself does not keep it.
mounts=()
for path in /etc/pip.conf /etc/xdg/pip /etc/ssl/certs /opt/wheels /opt/pypi /opt/pypi-more; do
    [ -e "$path" ] && mounts+=(-v "$path:$path:ro")
done
podman build --format docker --isolation chroot --build-arg PYTHON_IMAGE="$BASE" \
    "${mounts[@]}" -t "$IMAGE" . >"$OUT/build.log" 2>&1 \
    || { tail -20 "$OUT/build.log" >&2; exit 1; }
t_build=$(date +%s)
size=$(podman image inspect --format '{{.Size}}' "$IMAGE")
base_size=$(podman image inspect --format '{{.Size}}' "$BASE")

# A tiny exported model and one pose (the tests' model: a real graph, random weights).
"$PY" - "$OUT/model" <<'EOF'
import json, sys
from pathlib import Path
sys.path.insert(0, "tests")
from helpers.tiny_model import export_tiny_model
out = Path(sys.argv[1])
export_tiny_model(out / "scene.onnx", width=64, height=48)
(out / "pose.json").write_text(json.dumps({"width": 64, "height": 48}))
EOF

ctr=$(buildah from "$IMAGE")
server=""
cleanup() {
    [ -n "$server" ] && kill "$server" 2>/dev/null || true
    buildah rm "$ctr" >/dev/null 2>&1 || true
}
trap cleanup EXIT
buildah copy "$ctr" "$OUT/model/scene.onnx" /models/scene.onnx >/dev/null
buildah copy "$ctr" "$OUT/model/pose.json" /models/pose.json >/dev/null
port=$("$PY" -c "import socket; s=socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])")
read -r -a entry <<<"$(podman image inspect --format '{{range .Config.Entrypoint}}{{.}} {{end}}' "$IMAGE")"
buildah run --isolation chroot "$ctr" -- "${entry[@]}" --port "$port" >"$OUT/serve.log" 2>&1 &
server=$!
for _ in $(seq 1 100); do
    curl -sf "http://127.0.0.1:$port/healthz" >/dev/null 2>&1 && break
    sleep 0.2
done

# The image's own HEALTHCHECK command, run inside the image (its port swapped for ours).
"$PY" - "$IMAGE" "$port" >"$OUT/healthcheck.cmd" <<'EOF'
import json, subprocess, sys
image = json.loads(subprocess.run(["podman", "image", "inspect", sys.argv[1]], capture_output=True,
                                  text=True, check=True).stdout)[0]
cfg = image["Config"]
test = (cfg.get("Healthcheck") or image["Healthcheck"])["Test"]
assert test[0] == "CMD", test
print(json.dumps([a.replace(":8080/", f":{sys.argv[2]}/") for a in test[1:]]))
EOF
mapfile -t health < <("$PY" -c "import json,sys; print('\n'.join(json.load(open(sys.argv[1]))))" "$OUT/healthcheck.cmd")
health_ok=false
buildah run --isolation chroot "$ctr" -- "${health[@]}" >/dev/null 2>&1 && health_ok=true

curl -sf -H 'Content-Type: application/json' --data-binary @"$OUT/model/pose.json" \
    "http://127.0.0.1:$port/render" -o "$OUT/served.png"
buildah run --isolation chroot "$ctr" -- nerdf-render /models/pose.json -m /models/scene.onnx \
    -o /tmp/frames --quiet >/dev/null 2>&1
mnt=$(buildah mount "$ctr")
cp "$mnt/tmp/frames/frame_00000.png" "$OUT/cli.png"
buildah umount "$ctr" >/dev/null
same=false
cmp -s "$OUT/served.png" "$OUT/cli.png" && same=true
# The viewer page ships inside the image (package data) and is served at /.
viewer=false
curl -sf "http://127.0.0.1:$port/" -o "$OUT/viewer.html" && grep -q "viewer.js" "$OUT/viewer.html" \
    && viewer=true
torch_free=false
buildah run --isolation chroot "$ctr" -- python -c "import importlib.util as u, sys; sys.exit(any(u.find_spec(m) for m in ('torch', 'kornia', 'onnx')))" \
    && torch_free=true
kill "$server" 2>/dev/null || true
wait "$server" 2>/dev/null || true
server=""
t_end=$(date +%s)

"$PY" - "$OUT" "$size" "$base_size" "$health_ok" "$same" "$torch_free" "$viewer" \
    "$((t_base - t0))" "$((t_build - t_base))" "$((t_end - t0))" <<'EOF'
import json, sys
out, size, base, health, same, free, viewer, t_base, t_build, t_all = sys.argv[1:]
res = {"image": "localhost/nerdf-serve:check", "image_bytes": int(size),
       "image_mb": round(int(size) / 1e6, 1), "base_image_mb": round(int(base) / 1e6, 1),
       "added_by_nerdf_mb": round((int(size) - int(base)) / 1e6, 1),
       "healthcheck_passed": health == "true", "render_matches_cli_bytes": same == "true",
       "image_is_torch_free": free == "true", "viewer_page_served": viewer == "true",
       "base_seconds": int(t_base),
       "build_seconds": int(t_build), "total_seconds": int(t_all)}
open(f"{out}/container_check.json", "w").write(json.dumps(res, indent=1) + "\n")
print(json.dumps(res))
sys.exit(0 if all(res[k] for k in ("healthcheck_passed", "render_matches_cli_bytes",
                                    "image_is_torch_free", "viewer_page_served")) else 1)
EOF
