#!/usr/bin/env bash
# Pack Ray (cp312, the GPU machine's Python) and its dependencies for perf/device_run.sh: the wheel
# (~80 MB) is over one device call's 64 MiB, so this unpacks it, removes what a core-Ray batch
# solve never loads (Java jars, RLlib, Data, Serve, Train, Tune, LLM, the dashboard's web client)
# and xz-compresses the rest with the dependencies' wheels: ~23 MB in .device/ray/ray.tar.xz.
set -euo pipefail
version=${1:-$(python3 -c "import importlib.metadata as m; print(m.version('ray'))" 2>/dev/null || echo 2.60.1)}
top=$(git rev-parse --show-toplevel); out="$top/.device/ray"; tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
grep -qx '/.device/' "$top/.git/info/exclude" 2>/dev/null || echo '/.device/' >> "$top/.git/info/exclude"
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  --platform manylinux1_x86_64 -d "$tmp/wheels" "ray==$version" click filelock jsonschema \
  jsonschema-specifications referencing rpds-py attrs msgpack packaging protobuf pyyaml requests \
  charset-normalizer idna urllib3 certifi typing-extensions
mkdir -p "$tmp/site"; for w in "$tmp"/wheels/*.whl; do unzip -qo "$w" -d "$tmp/site"; done
(cd "$tmp/site/ray" && rm -rf jars rllib data serve train tune llm dashboard/client)
find "$tmp/site" -name __pycache__ -prune -exec rm -rf {} +
# The raylet, GCS server and _raylet.so ship with their symbol tables: stripped, 23 MB -> 18 MB packed.
find "$tmp/site" \( -name "*.so" -o -path "*/core/src/ray/*" \) -type f -exec strip --strip-unneeded {} + 2>/dev/null || true
mkdir -p "$out"; (cd "$tmp/site" && tar -cf - . | xz -T0 -9e) > "$out/ray.tar.xz.part" && mv "$out/ray.tar.xz.part" "$out/ray.tar.xz"
# Warp's two parts (../shared/tools/warp-for-device.sh) re-split so that the first one travels with the
# wheels a batch imports that the image lacks (.whl/: tqdm, potpourri3d, pyopencl, pytools, platformdirs,
# siphash24), which call 1 installs before it builds the batch's index in the background, and the second
# one with Ray and the run's scripts: part.aa = 64 MiB - the tracked tree - those wheels - 0.5 MB of
# margin (with the ICT tree at 13.1 MB and the three wheels the fit needs, part.ab + Ray + tree then
# fit one call too, with ~0.6 MB to spare).
warp="$top/.device/warp"
if [ -f "$warp/part.aa" ] && [ -f "$warp/part.ab" ]; then
  tree=$(git -C "$top" ls-files -z | (cd "$top" && xargs -0 du -cb) | tail -1 | cut -f1)
  wheels=$(cat "$top"/.whl/*.whl | wc -c)
  first=$(( 67108864 - tree - wheels - 500000 ))
  cat "$warp"/part.aa "$warp"/part.ab > "$tmp/warp.xz" && rm "$warp"/part.*
  split -b "$first" "$tmp/warp.xz" "$warp/part."
fi
ls -la "$out" "$warp"
