#!/usr/bin/env bash
# Fuzzes every parser of untrusted input with cargo-fuzz (libFuzzer), SECONDS per target
# (default 600): `fuzz/run.sh [SECONDS]`, or `TARGETS="onnx npz_input" fuzz/run.sh 60`.
# Installs a nightly toolchain and cargo-fuzz when they are missing; not part of CI. Each
# corpus is seeded from the repository's own files. A crash lands in fuzz/artifacts/TARGET/:
# fix it, then copy the input to tests/fuzz_regressions/TARGET/, which `cargo test` replays.
set -euo pipefail
cd "$(dirname "$0")"
seconds=${1:-600}
rustup toolchain list | grep -q '^nightly' || rustup toolchain install nightly --profile minimal
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked
repo=..
declare -A seeds=(
    [npz_input]="$repo/weights/bundled/sample-mmvr-00383.npz"
    [safetensors]="$repo/weights/bundled/model.safetensors"
    [raptr_config]="$repo/weights/presets/tiny.json $repo/weights/presets/hiber.json"
    [onnx]="$repo/weights/fixtures/onnx/ref-torchscript-folded.onnx.gz"
    [json_files]="$repo/weights/fixtures/calib.json"
    [datasets]="$repo/weights/fixtures/mmvr-sample/00383_bbox.npz $repo/weights/fixtures/mmvr-sample/00383_pose.npz"
    [radar]="$repo/weights/radar/iwr1843.json $repo/weights/fixtures/radar/two-lane.json"
)
for target in ${TARGETS:-npz_input safetensors raptr_config onnx json_files datasets radar}; do
    mkdir -p "corpus/$target"
    for seed in ${seeds[$target]}; do
        if [ -d "$seed" ]; then cp "$seed"/* "corpus/$target/" 2>/dev/null || true
        elif [ "${seed%.gz}" != "$seed" ]; then gunzip -c "$seed" > "corpus/$target/$(basename "${seed%.gz}")"
        else cp "$seed" "corpus/$target/"; fi
    done
    cp "$repo/tests/fuzz_regressions/$target"/* "corpus/$target/" 2>/dev/null || true
    echo "== $target: $seconds s"
    mkdir -p logs
    if cargo +nightly fuzz run "$target" "corpus/$target" -- \
        -max_total_time="$seconds" -rss_limit_mb=4096 -timeout=30 -max_len=2000000 \
        -print_final_stats=1 > "logs/$target.log" 2>&1; then
        echo "== $target: no crash"
    else
        echo "== $target: CRASH, input in fuzz/artifacts/$target/ (log: fuzz/logs/$target.log)"
    fi
    grep -E '^(stat::|#[0-9]+ +DONE|Done [0-9]+ runs)' "logs/$target.log" | tail -n 8 || true
done
