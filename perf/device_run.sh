#!/usr/bin/env bash
# The GPU-machine run. The device tool takes 64 MiB a call (the 12 MB tree included), so what the run
# needs travels over back-to-back calls on one warm machine (it is given back after ~30 s idle), each
# unpacking what it carries (setup is idempotent). Warp is split so that its parts fit beside the wheels
# and beside Ray:
#   call 1: carry .device/warp/part.aa and the wheels a batch imports that the image lacks
#           (.whl/ tqdm, potpourri3d, pyopencl, pytools, platformdirs, siphash24; exact names)
#           command: bash perf/device_run.sh prebuild      (the batch's index, built in the background)
#   call 2: carry .device/warp/part.ab .device/ray
#           command: bash perf/device_run.sh batch-min parity batch-test [batch-cl batch-share batch]
#   call 3 (raster, interactive): carry .whl .gl   command: bash perf/device_run.sh raster interactive-cl
# (warp: ../shared/tools/warp-for-device.sh, re-split by perf/pack_ray_for_device.sh; .device/ray/ray.tar.xz:
# the ray wheel and its pure dependencies unpacked, Java jars / RLlib / Data / Serve / Train / Tune /
# dashboard client removed.) On a fresh checkout, in this order (~4 min, nothing here needs the device):
#   bash ../shared/tools/warp-for-device.sh 1.19.0
#   python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
#     --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
#     --platform manylinux2014_x86_64 -d .whl tqdm==4.70.1 potpourri3d==1.4.0 pyopencl==2026.1.5 \
#     pytools==2026.1.1 platformdirs==4.14.10 siphash24==1.9
#   PATH=$PWD/.venv/bin:$PATH bash perf/pack_ray_for_device.sh    (the venv's Ray version; re-splits warp)
# The default solve's batch (steps disk, batch-fit, batch-test, processes, driver; its index is
# prebuild-fit's), in two calls since perf/pack_ray_for_device.sh leaves part.ab small enough to travel
# with Ray and the ~13 MB tree:
#   call 1: carry .device/warp/part.aa .whl      command: PREBUILD_POSES="300 892" bash perf/device_run.sh prebuild-fit
#   call 2: carry .device/warp/part.ab .device/ray   command: bash perf/device_run.sh disk batch-fit batch-test
#   (then, on the warm machine: bash perf/device_run.sh batch-fit-1000, the 1000-shape figure)
# Steps run in the order given; each writes its table under $OUT; one failing does not stop the rest.
set -u
out=${OUT:-/tmp/out}
mkdir -p /tmp/warp
[ -f .device/warp/part.aa ] && cp .device/warp/part.aa /tmp/warp/
if [ ! -d /tmp/warp/warp ] && [ -f /tmp/warp/part.aa ] && [ -f .device/warp/part.ab ]; then
  cat /tmp/warp/part.aa .device/warp/part.ab | xz -d | tar -x -C /tmp/warp || echo "warp unpack failed"
fi
# Wheels one by one (a call may carry a single one), each installed once.
for w in .whl/*.whl; do
  [ -f "$w" ] || continue; mark=/tmp/site/.done-$(basename "$w")
  [ -f "$mark" ] || { python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site "$w" && touch "$mark"; }
done
if [ -d .gl ] && [ ! -f /tmp/gl.done ]; then for f in .gl/*.deb; do dpkg -x "$f" /; done; ldconfig; touch /tmp/gl.done; fi
# Not under /tmp/ray: that is Ray's own session folder (logs, sockets).
if [ -f .device/ray/ray.tar.xz ] && [ ! -d /tmp/raypkg/ray ]; then mkdir -p /tmp/raypkg && xz -dc .device/ray/ray.tar.xz | tar -x -C /tmp/raypkg; fi
j=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json; [ -f $j ] && export __EGL_VENDOR_LIBRARY_FILENAMES=$j
l=$(ldconfig -p | awk '/libnvidia-opencl.so.1/{print $NF; exit}'); [ -n "$l" ] && mkdir -p /tmp/icd && echo "$l" > /tmp/icd/nvidia.icd && export OCL_ICD_VENDORS=/tmp/icd
# The package layout without a build step: kernels/ and fallback/ inside lgi_gpu, as installed.
rm -rf /tmp/pkg && mkdir -p /tmp/pkg/lgi_gpu && ln -sf "$PWD"/lgi_gpu/* /tmp/pkg/lgi_gpu/ && ln -sfn "$PWD/kernels" /tmp/pkg/lgi_gpu/kernels && ln -sfn "$PWD/fallback" /tmp/pkg/lgi_gpu/fallback
# Ray's dependencies (protobuf, yaml...) go last so the image's own come first where present.
export PYTHONPATH=/tmp/warp:/tmp/site:/tmp/pkg:/tmp/raypkg PYTHONUNBUFFERED=1 RAY_AUTH_MODE=disabled
nvidia-smi -L | tee "$out/gpu.txt"
# Exclusive-process compute mode lets one process per GPU hold a context (a Ray worker beside a driver that solved).
nvidia-smi --query-gpu=index,name,compute_mode,mig.mode.current --format=csv 2>&1 | tee -a "$out/gpu.txt"
[ -d /tmp/warp/warp ] || echo "warp not unpacked yet (call 1 copies part.aa, call 2 brings part.ab)"

repo=$PWD; mkdir -p /tmp/run
# Ray's own logs after a batch step.
raylogs() { for f in /tmp/ray/session_latest/logs/{raylet.out,raylet.err,gcs_server.err,runtime_env_agent.log,dashboard_agent.log} \
                     /tmp/ray/session_latest/logs/worker-*.{out,err} /tmp/ray/session_latest/logs/python-core-worker-*.log; do
              [ -s "$f" ] && { echo "== $f"; tail -n 40 "$f"; }; done > "$out/raylogs-$1.txt" 2>&1; }
run() { local name=$1 limit=$2; shift 2; echo "== $name"; timeout "$limit" "$@" 2>&1 | tee "$out/$name.txt" | tail -40; }
for name in "$@"; do
  case $name in
    env) run env 60 bash -c "python3 -VV; python3 -m pip list 2>/dev/null; nproc; free -g; df -h /tmp /dev/shm; ulimit -a" ;;
    parity) run parity 240 python3 -P -m pytest tests/test_kernel_parity.py tests/test_kernel_batch.py -q -k "not warp-cpu" -p no:cacheprovider ;;
    interactive) run interactive 150 python3 -P perf/bench_interactive.py --frames 100 --backends warp-cuda,numpy ;;
    interactive-cl) run interactive-cl 150 python3 -P perf/bench_interactive.py --frames 100 --backends warp-cuda --weight-method opencl ;;
    raster) run raster 240 python3 -P perf/bench_nn_raster.py --methods moderngl opencl --resolutions 512 1024 --repeat 10 --sets 3 ;;
    backends) run backends 300 python3 -P perf/bench_backends.py --backends numpy,warp-cuda --meshes base --shapes 200,1000 --frames 1000 --baseline-frames 20 --cache-dir /tmp/lgi_bench ;;
    sub2) run sub2 400 python3 -P perf/bench_backends.py --backends warp-cuda --meshes sub2 --shapes 200,1000 --frames 1000 --cache-dir /tmp/lgi_bench ;;
    big) run big 330 python3 -P perf/bench_backends.py --backends numpy,warp-cuda --meshes base --shapes 5000 --frames 1000 --baseline-frames 10 --cache-dir /tmp/lgi_bench ;;
    # ~9 GB of float32 shapes and a long dataset build: a call of its own.
    big-sub2) run big-sub2 560 python3 -P perf/bench_backends.py --backends warp-cuda --meshes sub2 --shapes 5000 --frames 1000 --cache-dir /tmp/lgi_bench ;;
    # From an empty folder: Ray puts the driver's working directory on its workers' sys.path ahead of
    # PYTHONPATH, and the checkout's lgi_gpu/ (without kernels/ and fallback/ mapped in) would shadow /tmp/pkg.
    # Each batch step ends with Ray's own logs (a 1-GPU row once ran out of time with no output;
    # it was not hung: 300-frame takes with ~120 sets of missing markers re-weight for ~8 s each on one core).
    batch) run batch 200 bash -c "cd /tmp/run && python3 -P $repo/perf/bench_batch.py --backend warp-cuda --gpus 1,2 --takes 3 --frames 300 --repeat 1 --probe-timeout 60"
           raylogs batch ;;
    # The same with the index's weights rasterised by OpenCL on the GPU (re-weighting in a few ms).
    batch-cl) run batch-cl 150 bash -c "cd /tmp/run && python3 -P $repo/perf/bench_batch.py --backend warp-cuda --weights opencl --gpus 1,2 --takes 8 --frames 300 --repeat 2 --probe-timeout 60"
              raylogs batch-cl ;;
    # Two takes at once on one GPU (each task asks half of it): does a second worker fill the GPU?
    batch-share) run batch-share 150 bash -c "cd /tmp/run && python3 -P $repo/perf/bench_batch.py --backend warp-cuda --weights opencl --workers 1,2 --gpus-per-task 0.5 --takes 8 --frames 300 --repeat 2 --no-serial --probe-timeout 60"
                 raylogs batch-share ;;
    # Call 1 (warp not whole yet): the batch's index built in the background on a copy of the package
    # (call 2 re-sends the tree under it), so that call 2's batch finds it cached (batch-min waits for it).
    prebuild) mkdir -p /tmp/lgi_bench && rm -rf /tmp/pkg_pre && cp -rL /tmp/pkg /tmp/pkg_pre && cp -r perf /tmp/pkg_pre/perf
              PYTHONPATH=/tmp/site:/tmp/pkg_pre setsid nohup bash -c "cd /tmp && python3 -P -c \"import sys; sys.path.insert(0, '/tmp/pkg_pre/perf'); from pathlib import Path; from bench_batch import cached_index; cached_index(300, Path('/tmp/lgi_bench'), print, 'opencl')\"; echo rc=\$? >> /tmp/lgi_bench/prebuild.log" > /tmp/lgi_bench/prebuild.log 2>&1 < /dev/null &
              echo $! > /tmp/lgi_bench/prebuild.pid; echo "prebuild started (pid $!)" ;;
    # The exact-weights index the default solve's benches use, built in the background (call 1 or 2).
    prebuild-fit) mkdir -p /tmp/lgi_bench
                  # A file with a main guard: the index build spawns its workers, which import the main module.
                  printf '%s\n' "import sys" "from pathlib import Path" "sys.path.insert(0, '$repo/perf')" \
                    "if __name__ == '__main__':" "    import bench_batch" \
                    "    for poses in sys.argv[1:]:" \
                    "        bench_batch.cached_index(int(poses), Path('/tmp/lgi_bench'), print)" > /tmp/prebuild_fit.py
                  # PREBUILD_POSES="300 892": the 1000-shape index too (step batch-fit-1000), ~1 min more.
                  rm -f /tmp/lgi_bench/prebuild-fit.done
                  setsid nohup bash -c "python3 -P /tmp/prebuild_fit.py ${PREBUILD_POSES:-300}; touch /tmp/lgi_bench/prebuild-fit.done" \
                    > /tmp/lgi_bench/prebuild-fit.log 2>&1 < /dev/null &
                  echo "prebuild-fit started" ;;
    # The one-GPU figure in the least device time: 4 takes x 300 frames, OpenCL weights, one timed batch.
    batch-min) p=$(cat /tmp/lgi_bench/prebuild.pid 2>/dev/null); for i in $(seq 60); do [ -n "$p" ] && kill -0 "$p" 2>/dev/null || break; sleep 1; done
               cat /tmp/lgi_bench/prebuild.log 2>/dev/null | tail -3
               run batch-min 150 bash -c "cd /tmp/run && python3 -P $repo/perf/bench_batch.py --backend warp-cuda --weights opencl --gpus 1 --takes 4 --frames 300 --repeat 1 --probe-timeout 45"
               raylogs batch-min ;;
    # The Ray batch test on warp-cuda (a GPU task per chunk), from an empty folder as above (the pack has
    # no warp-clang, so no warp-cpu here).
    batch-test) run batch-test 120 bash -c "cd /tmp/run && python3 -P -m pytest $repo/tests/test_batch.py -q -rs -k 'warp_batch and not warp-cpu' -p no:cacheprovider" ;;
    # The default solve's batch at a show's scale: Ray workers sharing the GPU (14 x 0.07 of it), each row
    # with the driver's CPU share (is the driver what sets the rate?); then the same host without Ray
    # (processes solving at once) and the batch's own ceiling (solves that return at once); the serial rows after the Ray rows.
    # Synced outputs by default and --no-sync on the same warm workers (SYNC=both): where the disk's
    # synced writes (step disk) are slower than the solves, they set the synced rows' rate. 128 takes:
    # the last, partly filled round of 12-14 workers weighs less than in 64.
    # Every index built first: a build beside a timed batch would take its CPUs.
    # BATCH_FLAGS: more of bench_batch.py's flags (--no-serial: the serial rows take ~60 s at 128 takes).
    batch-fit) for i in $(seq 240); do [ -f /tmp/lgi_bench/prebuild-fit.done ] && break; sleep 1; done
               tail -2 /tmp/lgi_bench/prebuild-fit.log 2>/dev/null
               run batch-fit 420 bash -c "cd /tmp/run && python3 -P $repo/perf/bench_batch.py --backend warp-cuda --method fit --workers ${WORKERS:-14} --gpus-per-task ${GPUS_PER_TASK:-0.07} --takes ${TAKES:-128} --frames 300 --repeat 1 --sync ${SYNC:-both} --probe-timeout 60 --cache-dir /tmp/lgi_bench ${BATCH_FLAGS:-}"
               raylogs batch-fit ;;
    disk) run disk 120 python3 -P perf/bench_disk.py --folder /tmp --processes 1,8,14 ;;
    # The same with the 1000-shape index (892 range-of-motion poses; PREBUILD_POSES="300 892" builds it).
    batch-fit-1000) for i in $(seq 240); do [ -f /tmp/lgi_bench/prebuild-fit.done ] && break; sleep 1; done
                    run batch-fit-1000 400 bash -c "cd /tmp/run && python3 -P $repo/perf/bench_batch.py --backend warp-cuda --method fit --poses 892 --workers ${WORKERS_1000:-14} --gpus-per-task ${GPUS_PER_TASK:-0.07} --takes ${TAKES:-128} --frames 300 --repeat 1 --sync ${SYNC:-both} --no-serial --probe-timeout 60 --cache-dir /tmp/lgi_bench ${BATCH_FLAGS:-}"
                    raylogs batch-fit-1000 ;;
    processes) run processes 300 python3 -P perf/bench_processes.py --backend warp-cuda ${MODES:-p1 p4 p8} --takes-each 4 --cache-dir /tmp/lgi_bench ;;
    driver) run driver 200 bash -c "cd /tmp/run && python3 -P $repo/perf/bench_batch_driver.py --workers ${WORKERS_DRIVER:-8} --takes ${TAKES:-64} --cache-dir /tmp/lgi_bench" ;;
    *) echo "unknown step $name" ;;
  esac
done
exit 0
