"""Per-stage share of `perf record` samples of `voxcast convert`: each user-space sample's inline
chain (addr2line -i) is searched innermost first for a function that names a converter stage.
Usage: perf record -F 1999 -o P.data voxcast convert ... --threads 1; python3 bench/perf_stages.py P.data VOXCAST_BINARY [-v]
(-v: print the inline chain of every sample no rule names, to stderr)"""
import subprocess, sys, collections
data, binary = sys.argv[1], sys.argv[2]
out = subprocess.run(["perf", "script", "--no-demangle", "-i", data, "-F", "ip,sym,symoff,dso"], capture_output=True, text=True).stdout
nm = {}
for l in subprocess.run(["nm", binary], capture_output=True, text=True).stdout.splitlines():
    q = l.split()
    if len(q) == 3: nm[q[2]] = int(q[0], 16)
samples = []
for line in out.splitlines():
    p = line.split(None, 1)
    if len(p) < 2: continue
    ip, rest = p[0], p[1]
    symoff = rest.split()[0]
    if "voxcast" in rest.split("(")[-1] and "+0x" in symoff:
        sym, off = symoff.rsplit("+0x", 1)
        if sym in nm: ip = "%x" % (nm[sym] + int(off, 16))
    samples.append((ip, rest))
user_ips = sorted({ip for ip, rest in samples if "voxcast" in rest.split("(")[-1]})
a2l = subprocess.run(["addr2line", "-C", "-f", "-i", "-a", "-e", binary], input="\n".join(user_ips) + "\n",
                     capture_output=True, text=True).stdout.splitlines()
chains, cur = {}, None
i = 0
while i < len(a2l):
    l = a2l[i]
    if l.startswith("0x"):
        cur = "%x" % int(l, 16); chains[cur] = []; i += 1; continue
    chains[cur].append((l, a2l[i + 1] if i + 1 < len(a2l) else "")); i += 2
rules = [("morton_from_rows", "Morton scatter (make_brick)"), ("rows_from_morton", "level read-back (LevelReader)"),
         ("row_errors", "stored brick error (brick_errors)"), ("x_pass", "pyramid filter (CoarseReader)"),
         ("make_brick", "Morton scatter (make_brick)"), ("value_range", "min/max/constant/CRC (finish_brick)"),
         ("finish_brick", "min/max/constant/CRC (finish_brick)"), ("crc32c", "min/max/constant/CRC (finish_brick)"),
         ("brick_errors", "stored brick error (brick_errors)"), ("int_errors", "stored brick error (brick_errors)"), ("LevelReader", "level read-back (LevelReader)"),
         ("filter_", "pyramid filter (CoarseReader)"), ("tap3", "pyramid filter (CoarseReader)"),
         ("CoarseReader", "pyramid filter (CoarseReader)"), ("SourceReader", "source read (SourceReader)"),
         ("write_bricks", "write_bricks (other)"), ("build_level", "build_level (other)")]
def stage(ip, rest):
    dso = rest.split("(")[-1]
    if "kernel" in dso:
        s0 = rest.split()[0].split("+0x")[0]
        return "kernel: " + s0 if s0 in ("_copy_to_iter", "copy_folio_from_iter_atomic", "clear_page_erms") else "kernel: other (page faults, file system)"
    if "voxcast" not in dso:
        s = rest.split()[0].split("+0x")[0]
        return "libc: " + ("memset" if "memset" in s else "memcpy" if "memcpy" in s or "memmove" in s else s)
    key = "%x" % int(ip, 16)
    for fn, _ in chains.get(key, []):
        for pat, name in rules:
            if pat in fn: return name
    if "-v" in sys.argv: print("other:", chains.get(key, [])[:3], file=sys.stderr)
    return "other user"
c = collections.Counter(stage(ip, rest) for ip, rest in samples)
n = sum(c.values())
for k, v in c.most_common():
    print(f"{100*v/n:5.1f} %  {v:6d}  {k}")
print(f"({n} samples)")
