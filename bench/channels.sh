#!/usr/bin/env bash
# Issue 21 item 1 measurements: convert 3 channels vs 1, render one channel vs two, and the
# single-channel regression against main's binary. Release binaries, 2 threads.
# Usage: bench/channels.sh WORKDIR (holding vec3.nii from `python bench/channels_gen.py
# WORKDIR/vec3.nii 256`); NEW is this build's voxcast, OLD the binary to compare against.
set -euo pipefail
NEW=${NEW:-$PWD/target/release/voxcast}
OLD=${OLD:?set OLD to the voxcast binary of the commit to compare against}
cd "$1"
echo "load: $(cat /proc/loadavg)"
for i in 1 2 3; do
  rm -rf all.vxc one.vxc
  /usr/bin/time -f "all3 %e s %M KiB" $NEW convert vec3.nii -o all.vxc --threads 2 2>&1 | grep -E "time|all3|channels|output"
  /usr/bin/time -f "one  %e s %M KiB" $NEW convert vec3.nii --channel 0 -o one.vxc --threads 2 2>&1 | grep -E "time|one |output"
done
du -sb all.vxc one.vxc
$NEW info all.vxc | grep -E "channel|size"
echo "load: $(cat /proc/loadavg)"
for i in 1 2 3; do
  for ch in 0 0,1 1; do
    $NEW render all.vxc --channels $ch -o r$ch.png --size 512x512 --threads 2 --stats-json > s.json
    python3 -c "import json;s=json.load(open('s.json'));print('$ch', 'time %.3f'%s['time_s'],'samples',s['samples'],'bytes',s['bytes_touched'],'bricks',s['bricks_touched'],[ (c['channel'],c['bytes']) for c in s['channels']])"
  done
  $NEW render all.vxc --channels 0 --renderer scalar -o r0s.png --size 512x512 --threads 2 --stats-json > s.json
  python3 -c "import json;s=json.load(open('s.json'));print('0 scalar', 'time %.3f'%s['time_s'],'samples',s['samples'],'bytes',s['bytes_touched'])"
done
echo "load: $(cat /proc/loadavg)"
# Single-channel regression: same dataset bytes, same PNG bytes, main vs this branch.
rm -rf em-old.vxc em-new.vxc
$OLD convert --generate em --dims 160,150,140 --dtype u16 --brick 32 -o em-old.vxc > /dev/null
$NEW convert --generate em --dims 160,150,140 --dtype u16 --brick 32 -o em-new.vxc > /dev/null
cmp em-old.vxc/meta.vxm em-new.vxc/meta.vxm && cmp em-old.vxc/data.vxd em-new.vxc/data.vxd && echo "convert: identical dataset bytes"
for args in "" "--lossless" "--mode mip" "--shading" "--renderer packlet --quality 2" "--tf em --no-preintegration"; do
  $OLD render em-old.vxc -o old.png --size 200x160 --threads 2 $args > /dev/null
  $NEW render em-old.vxc -o new.png --size 200x160 --threads 2 $args > /dev/null
  if cmp -s old.png new.png; then echo "render [$args]: identical PNG"; else echo "render [$args]: DIFFERENT"; fi
done
