#!/usr/bin/env bash
# The Python package's suite: build and install ./python with pip (maturin builds the extension),
# build the CLI the bit-exactness test compares against, then run pytest.
# Works on a fresh Debian machine as root: installs python3-venv when venv is missing.
set -euo pipefail
cd "$(dirname "$0")/../.."
ROOT=$PWD
TARGET=${CARGO_TARGET_DIR:-$ROOT/target}
mkdir -p "$TARGET" && TARGET=$(cd "$TARGET" && pwd)
VENV=${VOXCAST_VENV:-$TARGET/venv-python}

if ! python3 -c 'import ensurepip, venv' >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    apt-get update -qq && apt-get install -y -qq --no-install-recommends python3-venv python3-pip >/dev/null
  else
    echo "python3 has no venv/ensurepip: install python3-venv" >&2
    exit 1
  fi
fi

[ -x "$VENV/bin/python" ] || python3 -m venv "$VENV"
# shellcheck disable=SC1091
source "$VENV/bin/activate"
python -m pip install -q --disable-pip-version-check "maturin>=1.7,<2" "numpy>=1.21" "scipy>=1.7" "pytest>=7" \
  "zarr>=2.16" "dask[array]>=2023.1" "moto[server]>=5" "boto3>=1.28"

# The extension builds in $CARGO_TARGET_DIR/python (its own Cargo workspace and lock file, so it never
# waits on the main workspace's build lock); --no-build-isolation reuses the maturin above.
PYTARGET="$TARGET/python"
CARGO_TARGET_DIR="$PYTARGET" python -m pip install -q --disable-pip-version-check \
  --no-build-isolation --force-reinstall --no-deps "$ROOT/python"

# The extension crate is outside the main workspace, so scripts/test.sh's fmt and clippy miss it.
cargo fmt --manifest-path "$ROOT/python/Cargo.toml" -- --check
CARGO_TARGET_DIR="$PYTARGET" cargo clippy -q --manifest-path "$ROOT/python/Cargo.toml" --all-targets -- -D warnings

# The CLI for the "Python render equals CLI render" test, in the workspace's target/ with the
# test profile, so it reuses what scripts/test.sh's `cargo test --workspace` just compiled.
cargo build -q --profile test -p voxcast
export VOXCAST_CLI="$TARGET/debug/voxcast" VOXCAST_REQUIRE_CLI=1

# From the repository root, so the source folder python/voxcast (no extension) is not imported.
# pytest's temporary folders (tmp_path) go under the target folder and are removed afterwards,
# not kept in /tmp/pytest-of-$USER.
cd "$ROOT"
BASETEMP="$TARGET/tmp/pytest-$$"
trap 'rm -rf "$BASETEMP"' EXIT
python -m pytest -q -p no:cacheprovider --basetemp="$BASETEMP" python/tests
