#!/usr/bin/env bash
# The whole test suite: formatting, lints, docs, Rust tests, then each part's extra suite
# (importer fixtures, Python package, browser) from scripts/ci/*.sh.
# Works on a fresh Debian machine as root (installs what it needs); elsewhere install Rust stable
# (rustup), Python 3.9+ with venv, and Debian's chromium for the browser test.
# Everything it writes goes under the target folder ($CARGO_TARGET_DIR, else ./target): the build
# cache, the virtual environments, the downloaded scans, and its temporaries (target/tmp/suite-PID,
# removed at the end). /tmp and the working tree's untracked files are listed before and after;
# with CI=true anything new there fails the suite.
set -euo pipefail
cd "$(dirname "$0")/.."

step() { printf '\n==> %s\n' "$*"; }

if ! command -v cargo >/dev/null; then
  echo "cargo not found: install Rust stable with rustup (https://rustup.rs)" >&2
  exit 1
fi

TARGET=${CARGO_TARGET_DIR:-$PWD/target}
mkdir -p "$TARGET/tmp"
TARGET=$(cd "$TARGET" && pwd)
# Every cargo build below uses it, the fuzz crate's (its own workspace) too, as under .ci/run.
export CARGO_TARGET_DIR="$TARGET"
# Every temporary file of every test (Rust's tempfile and std::env::temp_dir, mktemp, pytest)
# lands here, and goes at the end, passed or failed.
SUITE_TMP="$TARGET/tmp/suite-$$"
mkdir -p "$SUITE_TMP"
tmp_before="$TARGET/tmp/tmp-before-$$"
list_tmp() { find /tmp -mindepth 1 -maxdepth 1 -printf '/tmp/%f\n' 2>/dev/null || true; }
# Untracked and ignored paths in the working tree, the target folder aside.
list_tree() { git status --porcelain --ignored 2>/dev/null | sed -n 's/^\(??\|!!\) //p' | grep -v '^target/' || true; }
outside() { { list_tmp; list_tree; } | LC_ALL=C sort; }
outside >"$tmp_before"
cleanup() { rm -rf "$SUITE_TMP" "$tmp_before"; }
trap cleanup EXIT
export TMPDIR="$SUITE_TMP"

step "cargo fmt --check"
cargo fmt --all -- --check

step "cargo clippy -D warnings"
cargo clippy --workspace --all-targets --quiet -- -D warnings

step "cargo doc"
RUSTDOCFLAGS="-D warnings" cargo doc --workspace --no-deps --quiet

step "cargo test"
# The publish tests kill conversions at chosen syscalls with strace (Debian package strace).
if ! command -v strace >/dev/null && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  apt-get update -qq && apt-get install -y -qq --no-install-recommends strace >/dev/null
fi
# The fixture tests run again with their fixtures in scripts/ci/io.sh, so here they may skip.
VOXCAST_FIXTURES_LATER=1 cargo test --workspace

step "MPI: the mpi feature's lints, render --mpi and convert --mpi under mpirun (docs/mpi.md)"
# Debian's OpenMPI and libclang (the MPI bindings' build runs bindgen). Elsewhere install an MPI
# library with its mpicc wrapper (OpenMPI, MPICH) and libclang, or run this step's commands by hand.
if ! command -v mpicc >/dev/null || ! ls /usr/lib/llvm-*/lib/libclang.so >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    apt-get update -qq && apt-get install -y -qq --no-install-recommends openmpi-bin libopenmpi-dev libclang-dev >/dev/null
  fi
fi
if command -v mpicc >/dev/null; then
  # mpirun refuses root unless told; the tests pass --oversubscribe for more ranks than cores.
  export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
  cargo clippy -p voxcast-mpi -p voxcast --features voxcast/mpi --all-targets --quiet -- -D warnings
  cargo test -p voxcast --features mpi --test cli_mpi
else
  echo "skipped: no MPI library (mpicc); install openmpi-bin libopenmpi-dev libclang-dev" >&2
  if [ "${CI:-}" = true ]; then
    echo "the MPI tests are required under CI=true" >&2
    exit 1
  fi
fi

step "fuzz corpus replay (stable)"
cargo test --manifest-path fuzz/Cargo.toml

for part in scripts/ci/*.sh; do
  [ -e "$part" ] || continue
  step "$part"
  bash "$part"
done

step "what the suite left outside $TARGET"
new=$(outside | LC_ALL=C comm -13 "$tmp_before" -)
if [ -n "$new" ]; then
  echo "new since the suite started (in /tmp, or untracked in the working tree):"
  printf '%s\n' "$new" | sed 's/^/  /'
  if [ "${CI:-}" = true ]; then
    echo "the suite must leave nothing outside $TARGET (CI=true)" >&2
    exit 1
  fi
  echo "(not failing: CI is not true, and other processes on this machine may have made them)"
else
  echo "nothing: /tmp and the working tree are as they were"
fi

step "all suites passed"
