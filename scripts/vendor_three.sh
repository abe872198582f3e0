#!/usr/bin/env bash
# Vendor the three.js files that the DCMM viewer inlines into its HTML pages.
#
# Usage: scripts/vendor_three.sh [VERSION]      (default: 0.169.0)
#
# Runs `npm pack three@VERSION` in a temporary directory (never inside the
# repo) and copies only four files into dcmm/viewer/vendor/:
#   build/three.module.min.js, examples/jsm/loaders/BVHLoader.js,
#   examples/jsm/controls/OrbitControls.js and LICENSE (as LICENSE-three.txt).
#
# Why 0.169.0: it is the last release whose build/three.module.min.js is a
# single self-contained ES module.  r170-r185 split it into three.module.min.js
# + three.core.min.js (relative import), and r186+ ship no minified build at
# all.  The viewer inlines modules as data: URLs, which cannot resolve
# relative imports, so it needs the single-file build.
set -euo pipefail

version="${1:-0.169.0}"
repo_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
dest="$repo_root/dcmm/viewer/vendor"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

cd "$work"
tarball="$(npm pack --silent "three@$version" | tail -n 1)"
tar -xzf "$tarball"
pkg="$work/package"

main="$pkg/build/three.module.min.js"
if [[ ! -f "$main" ]]; then
    echo "three@$version has no build/three.module.min.js; pick <= 0.169.0" >&2
    exit 1
fi
if grep -qE '(^|[;}])import *[{*a-zA-Z"]|from *"\./' "$main"; then
    echo "three@$version three.module.min.js imports other files; pick <= 0.169.0" >&2
    exit 1
fi

mkdir -p "$dest"
cp "$main" "$dest/three.module.min.js"
cp "$pkg/examples/jsm/loaders/BVHLoader.js" "$dest/BVHLoader.js"
cp "$pkg/examples/jsm/controls/OrbitControls.js" "$dest/OrbitControls.js"
cp "$pkg/LICENSE" "$dest/LICENSE-three.txt"

resolved="$(node -p "require('$pkg/package.json').version")"
{
    printf 'three %s\n' "$resolved"
    printf 'source: npm pack three@%s (scripts/vendor_three.sh)\n' "$resolved"
} > "$dest/VERSION.txt"
echo "vendored three $resolved into $dest"
