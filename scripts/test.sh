#!/usr/bin/env bash
# The whole test suite: formatting, lints, docs, Rust tests, then each part's extra suite
# (importer fixtures, Python package, browser) from scripts/ci/*.sh.
# Works on a fresh Debian machine as root (installs what it needs); elsewhere install Rust stable
# (rustup), Python 3.9+ with venv, and Debian's chromium for the browser test.
set -euo pipefail
cd "$(dirname "$0")/.."

step() { printf '\n==> %s\n' "$*"; }

if ! command -v cargo >/dev/null; then
  echo "cargo not found: install Rust stable with rustup (https://rustup.rs)" >&2
  exit 1
fi

step "cargo fmt --check"
cargo fmt --all -- --check

step "cargo clippy -D warnings"
cargo clippy --workspace --all-targets --quiet -- -D warnings

step "cargo doc"
RUSTDOCFLAGS="-D warnings" cargo doc --workspace --no-deps --quiet

step "cargo test"
cargo test --workspace

step "fuzz corpus replay (stable)"
cargo test --manifest-path fuzz/Cargo.toml

for part in scripts/ci/*.sh; do
  [ -e "$part" ] || continue
  step "$part"
  bash "$part"
done

step "all suites passed"
