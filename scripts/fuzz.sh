#!/usr/bin/env bash
# Run every fuzz target for SECONDS each (default 600), one after the other, with libFuzzer under
# cargo-fuzz on the nightly toolchain (installed here if missing, with cargo-fuzz). New corpus
# entries go to a scratch folder, the committed seeds in fuzz/corpus/<target>/ are only read;
# crashes land in fuzz/artifacts/<target>/ (copy them to fuzz/corpus/<target>/ to keep them: the
# stable `cargo test --manifest-path fuzz/Cargo.toml` replays both). Prints each target's exec
# count and result, and exits nonzero if any target found a crash.
#
#   scripts/fuzz.sh [SECONDS] [TARGET...]     env: FUZZ_SANITIZER=address|none (default address),
#                                              FUZZ_WORK (scratch folder)
set -euo pipefail
cd "$(dirname "$0")/.."
SECONDS_EACH=${1:-600}
shift || true
if ! rustup toolchain list | grep -q '^nightly'; then
    rustup toolchain install nightly --profile minimal
fi
if ! cargo +nightly fuzz --version >/dev/null 2>&1; then
    cargo install cargo-fuzz --locked
fi
TARGETS=("$@")
if [ ${#TARGETS[@]} -eq 0 ]; then
    mapfile -t TARGETS < <(cd fuzz && cargo +nightly fuzz list)
fi
SAN=${FUZZ_SANITIZER:-address}
WORK=${FUZZ_WORK:-$(mktemp -d "${TMPDIR:-/tmp}/voxcast-fuzz.XXXXXX")}
mkdir -p "$WORK"
(cd fuzz && cargo +nightly fuzz build -s "$SAN" -O)
status=0
for t in "${TARGETS[@]}"; do
    mkdir -p "$WORK/corpus/$t" fuzz/artifacts/"$t"
    log="$WORK/$t.log"
    echo "==> $t for ${SECONDS_EACH}s (log $log)"
    set +e
    (cd fuzz && cargo +nightly fuzz run -s "$SAN" -O "$t" "$WORK/corpus/$t" "corpus/$t" -- \
        -max_total_time="$SECONDS_EACH" -rss_limit_mb=2048 -timeout=20 \
        -print_final_stats=1) >"$log" 2>&1
    rc=$?
    set -e
    execs=$(grep -a 'stat::number_of_executed_units' "$log" | tail -1 | awk '{print $2}')
    if [ "$rc" -eq 0 ]; then
        echo "    $t: ${execs:-?} executions, no crash"
    else
        status=1
        echo "    $t: FAILED (exit $rc) after ${execs:-?} executions; see $log and fuzz/artifacts/$t/"
        grep -a -m3 -E 'ERROR|panicked|deadly signal' "$log" | sed 's/^/    /' || true
    fi
done
exit $status
