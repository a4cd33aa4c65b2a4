#!/usr/bin/env bash
# Builds the service image and registers a pair through a container of it.
#
#   scripts/container_smoke.sh            # podman if present, else a running docker, else podman
#   ENGINE=docker PORT=18080 scripts/container_smoke.sh
#
# Works offline: pip wheels are downloaded on the host into build/container/wheels, and when
# the base image cannot be pulled a local one is made with debootstrap and tagged with the
# Dockerfile's base name (needs root). Without models/indoor, a tiny bundle is built with the
# training side (.venv with the train extra) so the image still has a real bundle.
# Not part of CI: it needs a container engine and several minutes.
set -euo pipefail
cd "$(dirname "$0")/.."

# podman if present; docker only when its daemon answers (a docker CLI without one is common);
# otherwise podman, installed below
if [ -z "${ENGINE:-}" ]; then
    if command -v podman >/dev/null; then ENGINE=podman
    elif command -v docker >/dev/null && docker info >/dev/null 2>&1; then ENGINE=docker
    else ENGINE=podman; fi
fi
BASE_IMAGE=${BASE_IMAGE:-python:3.11-slim-bookworm}
IMAGE=${IMAGE:-localhost/amr-registration:smoke}
NAME=${NAME:-amr-smoke-$$}
PORT=${PORT:-18080}
PY=${PY:-.venv/bin/python}
WORK=build/container
SUITE=${SUITE:-bookworm}

say() { printf '\n== %s\n' "$*"; }

# What the script needs: with podman (the default) also runc, the OCI runtime it configures below,
# and debootstrap for the offline base image. As root with apt-get they are installed; otherwise
# the script says what is missing and stops.
need=()
command -v "$ENGINE" >/dev/null || need+=("$ENGINE")
[ "$ENGINE" = podman ] && { command -v runc >/dev/null || need+=(runc); }
command -v debootstrap >/dev/null || need+=(debootstrap)
if [ ${#need[@]} -gt 0 ]; then
    if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null; then
        say "installing ${need[*]} with apt-get"
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
    else
        echo "container_smoke: needs ${need[*]}; install them (as root: apt-get install ${need[*]}) and rerun" >&2
        exit 2
    fi
fi

# podman in a sandbox without CAP_SYS_RESOURCE and with hybrid cgroups needs these (see
# ../shared/design/SERVICE_NOTES.md); only written where no configuration exists yet.
if [ "$ENGINE" = podman ] && [ "$(id -u)" -eq 0 ] && [ ! -e /etc/containers/containers.conf ]; then
    say "writing /etc/containers/containers.conf (runc, cgroupfs, file events, nofile 4096)"
    mkdir -p /etc/containers
    cat > /etc/containers/containers.conf <<'EOF'
[containers]
default_ulimits = ["nofile=4096:4096", "nproc=4096:4096"]
[engine]
runtime = "runc"
cgroup_manager = "cgroupfs"
events_logger = "file"
EOF
fi

image_exists() { "$ENGINE" image inspect "$1" >/dev/null 2>&1; }

say "base image $BASE_IMAGE"
if ! image_exists "$BASE_IMAGE" && ! "$ENGINE" pull -q "$BASE_IMAGE" >/dev/null 2>&1; then
    echo "cannot pull $BASE_IMAGE: building a Debian $SUITE base with python3 by debootstrap"
    command -v debootstrap >/dev/null || { echo "need debootstrap (apt-get install debootstrap)" >&2; exit 1; }
    # The first Debian mirror apt uses (one-line or deb822 sources; comments skipped).
    mirror=$(cat /etc/apt/sources.list /etc/apt/sources.list.d/*.list /etc/apt/sources.list.d/*.sources \
             2>/dev/null | grep -E '^[[:space:]]*(deb|URIs:)[[:space:]]' | grep -oE 'https?://[^ ]+/debian/?' \
             | head -n1 || true)
    rootfs=$(mktemp -d)
    debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates "$SUITE" "$rootfs" \
        ${mirror:+"$mirror"} | tail -n 1
    tar -C "$rootfs" -c . | "$ENGINE" import --change 'CMD ["/bin/bash"]' - "$BASE_IMAGE" >/dev/null
    rm -rf "$rootfs"
fi

say "wheels of the runtime dependencies -> $WORK/wheels"
mkdir -p "$WORK/wheels"
"$PY" - > "$WORK/requirements.txt" <<'EOF'
import tomllib
project = tomllib.load(open("pyproject.toml", "rb"))["project"]
# what the Dockerfile installs: the core dependencies and the las extra
print("\n".join(project["dependencies"] + project["optional-dependencies"]["las"]))
EOF
# at the image's locked versions (container-constraints.txt), as the Dockerfile installs them
"$PY" -m pip download -q --only-binary=:all: -d "$WORK/wheels" -r "$WORK/requirements.txt" \
    -c container-constraints.txt "setuptools>=68" wheel
du -sh "$WORK/wheels" | cut -f1

bundle=models/indoor
if [ ! -f "$bundle/manifest.json" ]; then
    bundle="$WORK/bundle/indoor"
    if [ ! -f "$bundle/manifest.json" ]; then
        say "no models/indoor yet: building the tests' tiny bundle into $WORK/bundle"
        rm -rf "$WORK/bundle"
        (cd tests && OMP_NUM_THREADS=1 "../$PY" -c \
            "import pathlib, tiny; tiny.build_tiny_bundle(pathlib.Path('../$WORK/bundle'))" >/dev/null)
    fi
fi
echo "bundle: $bundle"

if command -v hadolint >/dev/null || [ -x .venv/bin/hadolint ]; then
    say "hadolint Dockerfile"
    "$(command -v hadolint || echo .venv/bin/hadolint)" Dockerfile && echo "clean"
fi

say "$ENGINE build -> $IMAGE"
start=$(date +%s)
"$ENGINE" build -q --pull=never --format docker -t "$IMAGE" \
    --build-arg BASE_IMAGE="$BASE_IMAGE" --build-arg BUNDLE_DIR="$bundle" . >/dev/null
echo "built in $(( $(date +%s) - start )) s; size $("$ENGINE" image inspect --format '{{.Size}}' "$IMAGE" \
    | awk '{printf "%.0f MB", $1 / 1e6}')"
"$ENGINE" run --rm --no-healthcheck --entrypoint python3 "$IMAGE" -c \
    "import importlib.util as u; print('torch in the image:', u.find_spec('torch') is not None)"

say "run $NAME on 127.0.0.1:$PORT"
trap '"$ENGINE" rm -f "$NAME" >/dev/null 2>&1 || true' EXIT
"$ENGINE" run -d --name "$NAME" -p "127.0.0.1:$PORT:8000" "$IMAGE" >/dev/null
url="http://127.0.0.1:$PORT"
for _ in $(seq 1 240); do
    curl -fs "$url/v2/health/ready" >/dev/null 2>&1 && break
    sleep 0.5
done
if ! curl -fs "$url/v2/health/ready" >/dev/null 2>&1; then
    echo "not ready after 120 s: $(curl -s "$url/v2/health/ready")" >&2
    "$ENGINE" logs "$NAME" 2>&1 | tail -n 20 >&2
    exit 1
fi
echo "ready: $(curl -s "$url/v2/health/ready")"
echo "user in the container: $("$ENGINE" exec "$NAME" id)"
echo "healthcheck: $("$ENGINE" healthcheck run "$NAME" >/dev/null 2>&1 && echo healthy || echo unhealthy)"
model_name=$("$PY" -c 'import json, sys; print(json.load(open(sys.argv[1]))["name"])' "$bundle/manifest.json")
echo "model: $(curl -s "$url/v2/models/$model_name" \
    | "$PY" -c 'import json, sys; m = json.load(sys.stdin); print(m["name"], m["versions"], "K =", m["default_steps"])')"

say "register examples/bunny through the container (multipart NPY, 2 mm voxel)"
curl -s -X POST "$url/v1/register/files" -F source=@examples/bunny/source.npy \
    -F target=@examples/bunny/target.npy -F voxel_size=0.002 -o "$WORK/smoke_result.json" -w 'HTTP %{http_code}\n'
"$PY" - "$WORK/smoke_result.json" examples/bunny/T_target_source.txt <<'EOF'
import json, sys
import numpy as np
from amr.geometry import relative_rotation_error, relative_translation_error
result = json.load(open(sys.argv[1]))
if "error" in result:
    sys.exit(f"registration failed: {result['error']}")
transform, truth = np.array(result["transform"]), np.loadtxt(sys.argv[2])
print("transform (source into target):")
print(np.array2string(transform, precision=4, suppress_small=True))
print(f"vs ground truth: RRE {relative_rotation_error(transform, truth):.2f} deg, "
      f"RTE {relative_translation_error(transform, truth) * 1000:.1f} mm")
print("timings:", {k: round(v, 3) for k, v in result["timings"].items()})
print("model:", result["model"], "steps run:", len(result["steps"]))
EOF
echo "server RSS after one registration: $("$ENGINE" exec "$NAME" grep VmRSS /proc/1/status | awk '{print $2/1024 " MiB"}')"
echo "log tail:"
"$ENGINE" logs "$NAME" 2>&1 | tail -n 4

# The viewer from the image (page, vendored three.js, shipped examples) in a headless Chromium:
# tests/test_viewer.py against a second container that sets an API key, as the test expects.
if [ -x "$(command -v chromium || true)" ] && [ -x "$(command -v chromedriver || true)" ]; then
    say "the viewer in headless Chromium against a container with an API key"
    key_port=$((PORT + 1))
    trap '"$ENGINE" rm -f "$NAME" "$NAME-key" >/dev/null 2>&1 || true' EXIT
    "$ENGINE" run -d --name "$NAME-key" -e AMR_API_KEY=viewer-test-key -p "127.0.0.1:$key_port:8000" \
        "$IMAGE" >/dev/null
    for _ in $(seq 1 240); do
        curl -fs "http://127.0.0.1:$key_port/v2/health/ready" >/dev/null 2>&1 && break
        sleep 0.5
    done
    AMR_VIEWER_TEST_URL="http://127.0.0.1:$key_port" "$PY" -m pytest -q -p no:cacheprovider tests/test_viewer.py
else
    echo "no chromium/chromedriver: the viewer check is skipped (apt-get install chromium chromium-driver)"
fi
say "smoke test passed"
