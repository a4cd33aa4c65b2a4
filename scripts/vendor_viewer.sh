#!/usr/bin/env bash
# Vendors the viewer's JavaScript from npm (versions pinned in service/api/viewer/package-lock.json)
# into service/api/viewer/static/vendor/, with its licence. The result is committed, so that a
# pip install or the container needs no npm and the page fetches nothing at run time; run this
# (`make vendor`) after changing the pin, and commit what it writes.
set -euo pipefail
cd "$(dirname "$0")/../service/api/viewer"
npm ci --ignore-scripts --no-audit --no-fund --silent
three=node_modules/three
out=static/vendor/three
rm -rf "$out" && mkdir -p "$out"
cp "$three/build/three.module.min.js" "$three/build/three.core.min.js" \
   "$three/examples/jsm/controls/OrbitControls.js" "$three/LICENSE" "$out/"
node -e "console.log(require('./$three/package.json').version)" > "$out/VERSION"
echo "vendored three $(cat "$out/VERSION") into service/api/viewer/$out"
