#!/usr/bin/env bash
# The viewer's end-to-end test: real headless Chromium (Debian's chromium package) driven by
# playwright-core, against `voxcast view` serving the demo dataset. Works on a fresh Debian
# machine as root: installs chromium and node/npm with apt when missing.
set -euo pipefail
cd "$(dirname "$0")/../.."

apt_install() {
  if [ "$(id -u)" != 0 ]; then
    echo "view.sh: $* missing; install it (Debian: apt-get install -y $*)" >&2
    exit 1
  fi
  if [ -z "$(find /var/lib/apt/lists -maxdepth 1 -name '*Packages*' -print -quit 2>/dev/null)" ]; then
    apt-get update -q
  fi
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "$@" ||
    { apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "$@"; }
}

command -v chromium >/dev/null || apt_install chromium
command -v node >/dev/null || apt_install nodejs
command -v npm >/dev/null || apt_install npm

TARGET=${CARGO_TARGET_DIR:-$PWD/target}
mkdir -p "$TARGET" && TARGET=$(cd "$TARGET" && pwd)
# playwright-core only (no browser download: it drives the system chromium), installed under the
# target folder (TARGET/view-e2e, kept as a cache) rather than into the source tree: the test
# script and its lock file are copied there and run from there.
e2e="$TARGET/view-e2e"
mkdir -p "$e2e"
cp crates/view/e2e/package.json crates/view/e2e/package-lock.json crates/view/e2e/e2e.mjs "$e2e/"
(cd "$e2e" && npm ci --no-audit --no-fund --silent)

# The test profile (optimised, see Cargo.toml) reuses what `cargo test --workspace` compiled.
cargo build --profile test -p voxcast --quiet
bin="$TARGET/debug/voxcast"
work="$TARGET/tmp/view-e2e-$$"
mkdir -p "$work"
trap 'rm -rf "$work"' EXIT
# The demo dataset (a 192^3 u16 CT-like volume).
"$bin" demo --dataset "$work/ct-192" -o "$work/demo.png" >/dev/null
# A two-channel dataset (issue 21): a CT and an EM volume as the channels of one NRRD file
# (the channel axis slowest), converted with every channel kept.
"$bin" generate ct -o "$work/a.raw" --dims 64,64,64 --dtype u16 >/dev/null
"$bin" generate em -o "$work/b.raw" --dims 64,64,64 --dtype u16 >/dev/null
cat "$work/a.raw" "$work/b.raw" >"$work/two.raw" && rm "$work/a.raw" "$work/b.raw"
printf 'NRRD0004\ntype: uint16\ndimension: 4\nsizes: 64 64 64 2\nkinds: domain domain domain list\nendian: little\nencoding: raw\ndata file: two.raw\n' >"$work/two.nhdr"
"$bin" convert "$work/two.nhdr" -o "$work/two-channels" >/dev/null
# A label overlay on the demo's grid (issue 21 item 2): an 8-bit CT-like volume converted as labels.
read -r dims brick < <("$bin" info "$work/ct-192" --json |
  python3 -c 'import json,sys; i = json.load(sys.stdin); print(",".join(map(str, i["dims"])), i["brick"])')
"$bin" generate ct -o "$work/seg.raw" --dims "$dims" --dtype u8 --seed 4 >/dev/null
"$bin" convert "$work/seg.raw" --dims "$dims" --dtype u8 --brick "$brick" --labels -o "$work/seg" >/dev/null
rm "$work/seg.raw"
node "$e2e/e2e.mjs" "$bin" "$work/ct-192" "$e2e/viewer.png" "$work/two-channels" "$work/seg"
