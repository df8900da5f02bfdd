#!/usr/bin/env bash
# Rebuild three.min.js from the npm registry: three.js and its OrbitControls, pinned, bundled and minified
# by esbuild into one script that defines the global THREE (three.js ships ES modules only, which an HTML
# file opened from disk cannot import). Needs node and npm; the result is committed, so nothing else does.
set -euo pipefail
THREE_VERSION=0.187.0
ESBUILD_VERSION=0.28.2
here="$(cd "$(dirname "$0")" && pwd)"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
cd "$work"
npm init -y >/dev/null
npm install --no-audit --no-fund --silent "three@$THREE_VERSION" "esbuild@$ESBUILD_VERSION"
cp "$here/three-entry.mjs" entry.mjs
{
  echo "/*! three.js $THREE_VERSION (npm three@$THREE_VERSION) with OrbitControls, bundled by esbuild $ESBUILD_VERSION"
  echo " *  (h3o/viz/viewer_static/build-three.sh). MIT licence: LICENSE-three.txt beside this file. */"
  ./node_modules/.bin/esbuild entry.mjs --bundle --minify --format=iife --global-name=THREE --legal-comments=inline --target=es2020 --log-level=warning
} > "$here/three.min.js"
cp node_modules/three/LICENSE "$here/LICENSE-three.txt"
sha256sum "$here/three.min.js"
