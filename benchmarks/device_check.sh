#!/usr/bin/env bash
# Everything flockrl checks on a GPU, in one call of a few minutes: the tests that compare the
# device with the CPU (tests/test_device.py, and the buffer tests, which run on CUDA too), the
# environment's and the update's throughput on the device, and the training loop's projected
# wall time of the paper's 300,000-episode run. Written for a machine without a package registry
# whose Python already has torch (the workplace's GPU machines): flockrl runs from src/, and
# the few pure-Python packages it needs that such an image lacks travel as wheels in .whl/.
#
#   bash benchmarks/device_check.sh --fetch-wheels   # here, once: gymnasium, pettingzoo -> .whl/
#   bash benchmarks/device_check.sh OUT_DIR          # there (default: $OUT, else ./device-check)
#   bash benchmarks/device_check.sh --suite OUT_DIR  # there, a second call: benchmarks/suite.py on
#                                                    # the device (JSON, PNGs, table; no peers there)
#
# Each step has its own time limit and a failing step does not stop the others; the exit status
# is the number of steps that failed. What each step printed is in OUT_DIR: system.json,
# tests.txt, env.json, update.json, log.txt. FLOCKRL_CHECK_DEVICE picks another device
# (FLOCKRL_CHECK_DEVICE=cpu runs the same steps here, tiny, to rehearse the script).
set -u -o pipefail
cd "$(dirname "$0")/.."

if [[ "${1:-}" == "--fetch-wheels" ]]; then
    mkdir -p .whl
    grep -qs '^/.whl/$' .git/info/exclude || echo /.whl/ >> .git/info/exclude
    for pkg in gymnasium==1.4.0 pettingzoo==1.28.0 farama-notifications==0.0.6; do
        python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
            --implementation cp --platform manylinux2014_x86_64 -d .whl "$pkg" || exit 1
    done
    ls .whl
    exit 0
fi

SUITE=0
if [[ "${1:-}" == "--suite" ]]; then SUITE=1; shift; fi
OUT_DIR=${1:-${OUT:-device-check}}
DEV=${FLOCKRL_CHECK_DEVICE:-cuda}
mkdir -p "$OUT_DIR"
LOG="$OUT_DIR/log.txt"
export PYTHONUNBUFFERED=1 FLOCKRL_TEST_DEVICE="$DEV"
if compgen -G ".whl/*.whl" > /dev/null; then
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
        --target /tmp/flockrl-site .whl/*.whl || exit 99
    export PYTHONPATH="$PWD/src:/tmp/flockrl-site${PYTHONPATH:+:$PYTHONPATH}"
else
    export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
fi
if [[ "$DEV" == cpu ]]; then  # a rehearsal (tests/test_benchmarks.py): the same steps, tiny
    ENV_ARGS=(--num-envs 1 16 --steps 4 --repeats 1)
    UPDATE_ARGS=(--batch 64 --calls 2 --repeats 1 --warmup 0 --buffer-fill 5000 --peak-size 512
                 --precisions fp32 --train-transitions 200 --train-batch 64
                 --train-buffer-size 20000)
    # the suite runs every test; the rehearsal only shows that the step runs and reports
    TEST_ARGS=(tests/test_device.py)
else
    # each size from 64 up compiles the fused step once (tens of seconds): few sizes
    ENV_ARGS=(--num-envs 1 1024 16384 65536 --steps 100 --repeats 5 --compile)
    UPDATE_ARGS=(--precisions fp32,bf16 --train-transitions 30000)
    TEST_ARGS=(tests/test_device.py tests/buffers)
fi

failed=0
step() {  # step NAME LIMIT_S OUTFILE CMD...: run with a time limit, output to OUTFILE and the log
    local name=$1 limit=$2 outfile=$3
    shift 3
    local t0=$SECONDS
    echo "== $name ($(date -u +%H:%M:%S), limit ${limit}s): $*" | tee -a "$LOG"
    timeout "$limit" "$@" > "$OUT_DIR/$outfile" 2>> "$LOG"
    local rc=$?
    tail -n 5 "$OUT_DIR/$outfile" | tee -a "$LOG"
    echo "== $name: exit $rc after $((SECONDS - t0)) s" | tee -a "$LOG"
    [[ $rc -eq 0 ]] || failed=$((failed + 1))
}

if command -v nvidia-smi > /dev/null; then
    nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv >> "$LOG"
fi
if [[ $SUITE == 1 ]]; then
    QUICK=()
    [[ "$DEV" == cpu ]] && QUICK=(--quick)
    step suite 540 suite.txt python3 benchmarks/suite.py --device "$DEV" --out "$OUT_DIR" "${QUICK[@]}"
    echo "device check: $failed step(s) failed" | tee -a "$LOG"
    exit "$failed"
fi
# the limits add up to 9 minutes, inside one call of the device tool (10)
step system 30 system.json python3 -m flockrl.machine --device "$DEV"
step tests 180 tests.txt python3 -m pytest -q -p no:cacheprovider "${TEST_ARGS[@]}"
step env 180 env.json python3 benchmarks/env_throughput.py --device "$DEV" --no-peers --json \
    "${ENV_ARGS[@]}"
step update 150 update.json python3 benchmarks/update_throughput.py --device "$DEV" --json \
    --no-agilerl "${UPDATE_ARGS[@]}"
echo "device check: $failed step(s) failed" | tee -a "$LOG"
exit "$failed"
