#!/usr/bin/env bash
# The default solve on the GPU machine: warp-cuda parity of its kernels, then its rates.
# Needs warp unpacked in /tmp/warp (../shared/tools/warp-for-device.sh; parts travel under .device/warp)
# and the wheels the image lacks under .whl (potpourri3d for the geodesics, shapely for the UV chart,
# threadpoolctl for the oracle blend's one BLAS thread; `pip download --no-deps` them for cp312).
#   bash perf/device_fit.sh unpack parity bench profile batch backends levers base
# Limits per step (s): PARITY_S, BENCH_S, PROFILE_S, BATCH_S, BACKENDS_S, LEVERS_S; PARITY_TESTS (default tests), SHAPES,
# FRAMES (bench_backends' take), REPEAT, METHODS, GAPS (profile a take with 3% missing when set).
# Step `base`: the steps BASE_STEPS (default `backends`) with an older version's code, on the same machine in the same call
# (the lent machines' hosts differ too much to compare across calls). BASE names its folder, made here by
#   rm -rf .device/base && mkdir -p .device/base && git archive COMMIT lgi_gpu kernels fallback perf \
#     | tar -x -C .device/base && rm -rf .device/base/lgi_gpu/data
# (the embedded data comes from this checkout); carry it. Its results go to $OUT/base.
set -u
out=${OUT:-/tmp/out}
mkdir -p /tmp/warp "$out"
for step in "$@"; do
  case $step in
    copy-aa) cp .device/warp/part.aa /tmp/warp/ ;;
    unpack)
      [ -f .device/warp/part.aa ] && cp .device/warp/part.aa /tmp/warp/
      # Only with both parts: a first part alone would unpack a partial warp that later calls keep.
      if [ ! -d /tmp/warp/warp ] && [ -f /tmp/warp/part.aa ] && [ -f .device/warp/part.ab ]; then
        cat /tmp/warp/part.aa .device/warp/part.ab | xz -d | tar -x -C /tmp/warp || { echo "warp unpack failed"; rm -rf /tmp/warp/warp; }
      fi
      for w in .whl/*.whl; do [ -f "$w" ] && python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site "$w"; done
      ;;
  esac
done
# The package layout without a build step: kernels/ and fallback/ inside lgi_gpu, as installed.
package_layout() {
  rm -rf /tmp/pkg && mkdir -p /tmp/pkg/lgi_gpu && ln -sf "$PWD"/lgi_gpu/* /tmp/pkg/lgi_gpu/ \
    && ln -sfn "$PWD/kernels" /tmp/pkg/lgi_gpu/kernels && ln -sfn "$PWD/fallback" /tmp/pkg/lgi_gpu/fallback
}
package_layout
export PYTHONPATH=/tmp/warp:/tmp/site:/tmp/pkg PYTHONUNBUFFERED=1
nvidia-smi -L | tee "$out/gpu.txt"
for step in "$@"; do
  case $step in
    parity) timeout "${PARITY_S:-420}" python3 -P -m pytest ${PARITY_TESTS:-tests} -v --tb=short -k cuda -rs -p no:cacheprovider 2>&1 \
              | tee "$out/parity.txt" | tail -25 ;;
    bench) timeout "${BENCH_S:-200}" python3 -P perf/bench_fit.py --backends warp-cuda --shapes "${SHAPES:-408,1000}" \
             --frames 600 --repeat "${REPEAT:-2}" --cache-dir /tmp/lgi_bench 2>&1 | tee "$out/bench_fit.txt" | tail -20 ;;
    profile) timeout "${PROFILE_S:-120}" python3 -P perf/profile_fit.py --backend warp-cuda --shapes "${SHAPES%%,*}" \
               --frames 600 ${GAPS:+--gaps} --cache-dir /tmp/lgi_bench 2>&1 | tee "$out/profile_fit${GAPS:+_gaps}.txt" \
               | sed -n 1,45p ;;
    backends) timeout "${BACKENDS_S:-200}" python3 -P perf/bench_backends.py --backends warp-cuda --meshes base \
                --shapes "${SHAPES%%,*}" --frames "${FRAMES:-1000}" --cache-dir /tmp/lgi_bench 2>&1 \
                | tee "$out/bench_backends.txt" | tail -6 ;;
    base) base=${BASE:-.device/base}
          ln -sfn "$PWD/lgi_gpu/data" "$base/lgi_gpu/data"
          (cd "$base" && OUT="$out/base" SHAPES="${SHAPES:-1000}" BACKENDS_S="${BACKENDS_S:-200}" \
             bash perf/device_fit.sh ${BASE_STEPS:-backends} >/dev/null 2>&1)
          grep -h -e "warp-cuda:" -e "clean-take rate" "$out"/base/bench_*.txt | cut -c1-300
          package_layout ;;   # this checkout's again, for the steps after this one
    levers) shapes=${SHAPES:-1000}
            timeout "${LEVERS_S:-200}" python3 -P perf/bench_levers.py --shapes "${shapes%%,*}" --frames "${FRAMES:-1000}" \
              --cache-dir /tmp/lgi_bench 2>&1 | tee "$out/bench_levers.txt" | tail -12 ;;
    batch) for method in ${METHODS:-fit paper}; do
             timeout "${BATCH_S:-150}" python3 -P perf/bench_batch.py --backend warp-cuda --method $method --workers "" \
               --takes 4 --frames 300 --repeat "${REPEAT:-2}" --cache-dir /tmp/lgi_bench 2>&1 \
               | tee "$out/bench_batch_$method.txt" | tail -9
           done ;;
  esac
done
