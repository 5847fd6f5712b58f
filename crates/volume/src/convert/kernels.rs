//! The converter's per-voxel loops for 8- and 16-bit voxels: the pyramid filter's passes, the
//! stored brick error and the Morton reorder both ways.
//!
//! Each loop is written once, as an `#[inline(always)]` body in integers, and compiled twice:
//! for the portable target and inside an entry point that enables exactly
//! [`crate::isa::AVX2_FEATURES`], where the compiler vectorizes it 8 or 16 lanes wide. The
//! public-in-crate wrappers take an [`Isa`] and cap it at what the CPU has, so no caller can
//! run an instruction the CPU lacks. Integer arithmetic gives the same bits on both paths.

use crate::isa::Isa;
use voxcast_format::BrickIndexer;

/// Voxel types whose filter sums fit an `i32` (at most 64 times the largest magnitude): for
/// them the filter runs in integers, which is exact, so it gives bit for bit what the f64 filter
/// gives (every partial sum of the f64 filter is exact too: a multiple of 1/64 below 2^23).
pub(super) trait SmallInt: bytemuck::Pod + Send + Sync {
    fn widen(self) -> i32;
    /// `v` is in range (a weighted mean of values of this type).
    fn narrow(v: i32) -> Self;
}

macro_rules! small_int {
    ($($t:ty),*) => {$(
        impl SmallInt for $t {
            #[inline(always)]
            fn widen(self) -> i32 {
                self as i32
            }
            #[inline(always)]
            fn narrow(v: i32) -> Self {
                v as $t
            }
        }
    )*};
}
small_int!(u8, i8, u16, i16);

/// Runs `$body` on the AVX2 entry point `$avx2` when `$isa` (capped at the CPU's) allows it.
macro_rules! dispatch {
    ($isa:expr, $avx2:ident, $body:ident, ($($arg:expr),*)) => {{
        #[cfg(target_arch = "x86_64")]
        if $isa.capped() >= Isa::Avx2 {
            // SAFETY: `capped` is at most `Isa::detect()`, which checked every feature of
            // AVX2_FEATURES, the list the entry point enables.
            return unsafe { $avx2($($arg),*) };
        }
        let _ = $isa;
        $body($($arg),*)
    }};
}

/// Declares the AVX2 entry point `$avx2` of the body `$body`.
macro_rules! avx2_entry {
    ($avx2:ident, $body:ident, <$($g:ident: $b:path),*>, ($($arg:ident: $ty:ty),*) -> $ret:ty) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma,bmi1,bmi2")]
        unsafe fn $avx2<$($g: $b),*>($($arg: $ty),*) -> $ret {
            $body($($arg),*)
        }
    };
}

/// `s / 64` rounded to nearest, ties away from zero: what `T::from_f64` does with the f64 filter's
/// (exact) value `s / 64`.
#[inline(always)]
pub(super) fn div64_round(s: i32) -> i32 {
    let m = (s.unsigned_abs() + 32) >> 6;
    if s < 0 {
        -(m as i32)
    } else {
        m as i32
    }
}

/// The filter's taps along x for every coarse voxel of a row: a table, and the run where the
/// taps are regular (`2j - 1, 2j, 2j + 1` shifted by a constant, no clamping), which the x pass
/// computes without the table.
pub(super) struct XTaps<'a> {
    pub table: &'a [[usize; 3]],
    /// `(lo, hi, first)`: coarse voxels `lo..hi` read fine voxels `first + 2 (j - lo) + {0, 1, 2}`.
    regular: Option<(usize, usize, usize)>,
}

impl<'a> XTaps<'a> {
    pub fn new(table: &'a [[usize; 3]]) -> XTaps<'a> {
        let is_regular = |j: usize, first: usize, lo: usize| {
            let t = first + 2 * (j - lo);
            table[j] == [t, t + 1, t + 2]
        };
        // Only the first and last taps can be clamped (at the volume's faces).
        let lo = usize::from(table.len() > 1 && table[0][0] == table[0][1]);
        let mut hi = table.len();
        if hi > lo + 1 && table[hi - 1][1] == table[hi - 1][2] {
            hi -= 1;
        }
        let regular = (lo < hi)
            .then(|| table[lo][0])
            .filter(|&first| (lo..hi).all(|j| is_regular(j, first, lo)))
            .map(|first| (lo, hi, first));
        XTaps { table, regular }
    }
}

/// The x pass of [`filter_plane`]: `out[j] = row[t0] + 2 row[t1] + row[t2]` for each coarse
/// voxel's taps, over every row of a fine plane.
#[inline(always)]
fn x_pass_body<P: SmallInt>(plane: &[P], fx: usize, taps: &XTaps<'_>, out: &mut [i32], pairs: &mut Vec<i32>) {
    let cx = taps.table.len();
    for (row, xp) in plane.chunks_exact(fx).zip(out.chunks_exact_mut(cx)) {
        let table_tap = |t: &[usize; 3]| row[t[0]].widen() + 2 * row[t[1]].widen() + row[t[2]].widen();
        match taps.regular {
            Some((lo, hi, first)) => {
                // Sums of neighbours, then sums of neighbouring pairs of them:
                // (a + b) + (b + c) = a + 2b + c.
                let src = &row[first..first + 2 * (hi - lo) + 1];
                pairs.clear();
                pairs.extend(src.iter().zip(&src[1..]).map(|(a, b)| a.widen() + b.widen()));
                for (o, p) in xp[lo..hi].iter_mut().zip(pairs.chunks_exact(2)) {
                    *o = p[0] + p[1];
                }
                for j in (0..lo).chain(hi..cx) {
                    xp[j] = table_tap(&taps.table[j]);
                }
            }
            None => {
                for (o, t) in xp.iter_mut().zip(taps.table) {
                    *o = table_tap(t);
                }
            }
        }
    }
}

/// The buffers of [`filter_plane`]: the x pass (`fy * cx`), the y pass (`cx * cy`) of the fine
/// plane `held`, the sum over z (`cx * cy`) and the x pass's pair sums. `held` lets the next
/// coarse plane reuse its first fine plane, the last of the plane before (2k + 1 is a tap of
/// both k and k + 1), so each fine plane is filtered along x and y once instead of 1.5 times.
pub(super) struct FilterScratch {
    pub xpass: Vec<i32>,
    pub plane: Vec<i32>,
    pub acc: Vec<i32>,
    pub pairs: Vec<i32>,
    pub held: Option<usize>,
}

impl FilterScratch {
    /// For fine planes of `fy` rows and coarse planes of `cx * cy` voxels.
    pub fn new(fy: usize, cx: usize, cy: usize) -> FilterScratch {
        FilterScratch {
            xpass: vec![0; fy * cx],
            plane: vec![0; cx * cy],
            acc: vec![0; cx * cy],
            pairs: Vec::new(),
            held: None,
        }
    }
}

/// One coarse plane of the separable 1-2-1 filter, from the fine planes `fz` (its z taps): x pass
/// and y pass of each fine plane (unless `s` holds it already), weighted sum over z, rounded
/// once into `dst`. One `s` serves one fine box only.
#[inline(always)]
fn filter_plane_body<P: SmallInt>(
    fine: &[P],
    fz: &[usize; 3],
    x: &XTaps<'_>,
    ty: &[[usize; 3]],
    [fx, fy]: [usize; 2],
    s: &mut FilterScratch,
    dst: &mut [P],
) {
    let cx = x.table.len();
    let FilterScratch {
        xpass,
        plane,
        acc,
        pairs,
        held,
    } = s;
    for (t, &z) in fz.iter().enumerate() {
        if *held != Some(z) {
            x_pass_body(&fine[z * fx * fy..(z + 1) * fx * fy], fx, x, xpass, pairs);
            // Along y: whole rows at once.
            for (p, tp) in plane.chunks_exact_mut(cx).zip(ty) {
                let (a, b, c) = (
                    &xpass[tp[0] * cx..][..cx],
                    &xpass[tp[1] * cx..][..cx],
                    &xpass[tp[2] * cx..][..cx],
                );
                for (i, o) in p.iter_mut().enumerate() {
                    *o = a[i] + 2 * b[i] + c[i];
                }
            }
            *held = Some(z);
        }
        // Along z.
        match t {
            0 => acc.copy_from_slice(plane),
            1 => acc.iter_mut().zip(plane.iter()).for_each(|(a, p)| *a += 2 * p),
            _ => acc.iter_mut().zip(plane.iter()).for_each(|(a, p)| *a += p),
        }
    }
    for (d, &a) in dst.iter_mut().zip(acc.iter()) {
        *d = P::narrow(div64_round(a));
    }
}

avx2_entry!(filter_plane_avx2, filter_plane_body, <P: SmallInt>,
    (fine: &[P], fz: &[usize; 3], x: &XTaps<'_>, ty: &[[usize; 3]], f: [usize; 2],
     s: &mut FilterScratch, dst: &mut [P]) -> ());

/// [`filter_plane_body`] on `isa` (capped at the CPU's).
#[allow(clippy::too_many_arguments)]
pub(super) fn filter_plane<P: SmallInt>(
    isa: Isa,
    fine: &[P],
    fz: &[usize; 3],
    x: &XTaps<'_>,
    ty: &[[usize; 3]],
    f: [usize; 2],
    s: &mut FilterScratch,
    dst: &mut [P],
) {
    dispatch!(isa, filter_plane_avx2, filter_plane_body, (fine, fz, x, ty, f, s, dst))
}

/// One coarse brick's place in the boxes of the stored-error loop (absolute voxel indices): the
/// fine and coarse boxes, the brick's first and last coarse voxel and last finer voxel.
pub(super) struct ErrorFrame {
    pub flo: [u64; 3],
    pub fsize: [u64; 3],
    pub co: [u64; 3],
    pub csize: [u64; 3],
    pub clo: [u64; 3],
    pub chi: [u64; 3],
    pub fhi: [u64; 3],
}

/// One fine row against 8 x its reconstruction (`r8`, as long): the largest `|8 fine - 8 recon|`
/// and the sum of their squares. One pass without strides (i32 lanes for the errors, u64 for
/// the squares); the loop over pairs of fine voxels it replaced took 7 % more samples (perf, ct
/// 2048x2048x256): the loop waits on memory more than it computes.
#[inline(always)]
fn row_errors<P: SmallInt>(fine: &[P], r8: &[i32]) -> (u32, u64) {
    let (mut m, mut s) = (0u32, 0u64);
    for (f, &r) in fine.iter().zip(r8) {
        let e = (8 * f.widen() - r).unsigned_abs();
        m = m.max(e);
        // |e| < 2^20: each square fits 40 bits, a row's sum an u64.
        s += e as u64 * e as u64;
    }
    (m, s)
}

/// 8 x the linear reconstruction at the fine voxels of a row from 4 x its coarse row (`row4`):
/// even fine voxels sit on a coarse voxel (2 row4[k]), odd ones halfway between two
/// (row4[k] + row4[k + 1]). `r8` holds at most `2 * row4.len() - 1` voxels.
#[inline(always)]
fn expand_row(row4: &[i32], r8: &mut [i32]) {
    let pairs = r8.len() / 2;
    for ((r, &a), &b) in r8.chunks_exact_mut(2).zip(row4).zip(&row4[1..=pairs]) {
        r[0] = 2 * a;
        r[1] = a + b;
    }
    if r8.len() % 2 == 1 {
        r8[2 * pairs] = 2 * row4[pairs];
    }
}

/// The integer sums of the stored-error loop for one brick over some of its finer planes,
/// scaled by 8 (see [`int_errors_body`]): they add up exactly over disjoint plane ranges.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(super) struct ErrorSums {
    pub max: u32,
    pub sum: u128,
    pub n: u64,
}

impl ErrorSums {
    pub fn add(self, o: ErrorSums) -> ErrorSums {
        ErrorSums {
            max: self.max.max(o.max),
            sum: self.sum + o.sum,
            n: self.n + o.n,
        }
    }

    /// The f64 loop's (max, sum of squares, count): max e = max / 8, sum of e^2 = sum / 64, both
    /// exact while the sum stays below 2^53; `None` when it does not (the caller then runs the
    /// f64 loop).
    pub fn exact(self) -> Option<(f64, f64, u64)> {
        (self.sum < 1u128 << 53).then(|| (self.max as f64 / 8.0, self.sum as f64 / 64.0, self.n))
    }
}

/// The stored-error loop for 8- and 16-bit types, in integers, for a row of bricks (`frames`:
/// consecutive along x, one y and z) over its finer planes `planes.0 ..= planes.1` (within
/// `2 * clo[2] ..= fhi[2]`, so workers can share a row): every term of the f64 loop is a
/// multiple of 1/64 (the reconstruction of 1/8, its square of 1/64), so with everything scaled
/// by 8 the errors are exact integers, and so is their sum in any order. Returns the sums per
/// brick ([`ErrorSums::exact`] gives the f64 loop's values). Each finer row is read once for the
/// whole row of bricks, in memory order.
#[inline(always)]
fn int_errors_body<P: SmallInt>(fine: &[P], coarse: &[P], frames: &[ErrorFrame], planes: (u64, u64)) -> Vec<ErrorSums> {
    let (Some(f), Some(last)) = (frames.first(), frames.last()) else {
        return Vec::new();
    };
    debug_assert!(frames
        .iter()
        .all(|b| (b.clo[1], b.clo[2], b.fhi[1], b.fhi[2]) == (f.clo[1], f.clo[2], f.fhi[1], f.fhi[2])));
    debug_assert!(2 * f.clo[2] <= planes.0 && planes.1 <= f.fhi[2]);
    let (cx, cy) = (f.csize[0] as usize, f.csize[1] as usize);
    let (fx, fy) = (f.fsize[0] as usize, f.fsize[1] as usize);
    // The two coarse taps (box-relative) of a finer voxel: the same one twice on a coarse voxel.
    let tap = |a: usize, v: u64| -> (usize, usize) {
        let j = (v / 2 - f.co[a]) as usize;
        (j, j + (v % 2) as usize)
    };
    // The coarse x span of the row of bricks.
    let x_lo = f.clo[0];
    let ncx = (last.chi[0] - x_lo + 1) as usize;
    let i0 = (x_lo - f.co[0]) as usize;
    let mut row4 = vec![0i32; ncx];
    let mut r8 = vec![0i32; (last.fhi[0] - 2 * x_lo + 1) as usize];
    let mut acc = vec![ErrorSums::default(); frames.len()];
    for z in planes.0..=planes.1 {
        let (z0, z1) = tap(2, z);
        for y in 2 * f.clo[1]..=f.fhi[1] {
            let (y0, y1) = tap(1, y);
            // 4 x the coarse row's bilinear value at this (y, z).
            let at = |zz: usize, yy: usize| &coarse[(zz * cy + yy) * cx + i0..][..ncx];
            let (a0, a1, b0, b1) = (at(z0, y0), at(z0, y1), at(z1, y0), at(z1, y1));
            for (k, r) in row4.iter_mut().enumerate() {
                *r = a0[k].widen() + a1[k].widen() + b0[k].widen() + b1[k].widen();
            }
            expand_row(&row4, &mut r8);
            let frow = ((z - f.flo[2]) as usize * fy + (y - f.flo[1]) as usize) * fx;
            for (b, a) in frames.iter().zip(acc.iter_mut()) {
                let fr = &fine[frow + (2 * b.clo[0] - f.flo[0]) as usize..=frow + (b.fhi[0] - f.flo[0]) as usize];
                let rr = &r8[(2 * (b.clo[0] - x_lo)) as usize..=(b.fhi[0] - 2 * x_lo) as usize];
                let (rmax, rsum) = row_errors(fr, rr);
                *a = a.add(ErrorSums {
                    max: rmax,
                    sum: rsum as u128,
                    n: fr.len() as u64,
                });
            }
        }
    }
    acc
}

avx2_entry!(int_errors_avx2, int_errors_body, <P: SmallInt>,
    (fine: &[P], coarse: &[P], frames: &[ErrorFrame], planes: (u64, u64)) -> Vec<ErrorSums>);

/// [`int_errors_body`] on `isa` (capped at the CPU's).
pub(super) fn int_errors<P: SmallInt>(
    isa: Isa,
    fine: &[P],
    coarse: &[P],
    frames: &[ErrorFrame],
    planes: (u64, u64),
) -> Vec<ErrorSums> {
    dispatch!(isa, int_errors_avx2, int_errors_body, (fine, coarse, frames, planes))
}

/// A full Morton brick's voxels (`ix`, even extents) into row-major order, x fastest: each 2x2x2
/// block is 8 consecutive entries (x is bit 0, y bit 1, z bit 2 of the index, x's next bit is
/// bit 3), so four voxels along x of four rows are 16 consecutive entries, a transpose of 4 x 4
/// pairs. The inverse of [`morton_from_rows`].
#[inline(always)]
fn rows_from_morton_body<T: bytemuck::Pod>(brick: &[T], ix: &BrickIndexer, out: &mut [T]) {
    let [ex, ey, ez] = ix.extent().map(|e| e as usize);
    let (txs, tys, tzs) = (ix.x(), ix.y(), ix.z());
    let quads = ex - ex % 4;
    for w in (0..ez).step_by(2) {
        for v in (0..ey).step_by(2) {
            let base = (tys[v] + tzs[w]) as usize;
            let (top, bottom) = out[(w * ey + v) * ex..].split_at_mut(ey * ex);
            let (r00, r10) = top.split_at_mut(ex);
            let (r01, r11) = bottom.split_at_mut(ex);
            let (r10, r11) = (&mut r10[..ex], &mut r11[..ex]);
            for u in (0..quads).step_by(4) {
                let o = base + txs[u] as usize;
                let b: &[T; 16] = brick[o..o + 16].try_into().expect("16 entries");
                r00[u..u + 4].copy_from_slice(&[b[0], b[1], b[8], b[9]]);
                r10[u..u + 4].copy_from_slice(&[b[2], b[3], b[10], b[11]]);
                r01[u..u + 4].copy_from_slice(&[b[4], b[5], b[12], b[13]]);
                r11[u..u + 4].copy_from_slice(&[b[6], b[7], b[14], b[15]]);
            }
            for u in (quads..ex).step_by(2) {
                let o = base + txs[u] as usize;
                let b = &brick[o..o + 8];
                (r00[u], r00[u + 1], r10[u], r10[u + 1]) = (b[0], b[1], b[2], b[3]);
                (r01[u], r01[u + 1], r11[u], r11[u + 1]) = (b[4], b[5], b[6], b[7]);
            }
        }
    }
}

avx2_entry!(rows_from_morton_avx2, rows_from_morton_body, <T: bytemuck::Pod>,
    (brick: &[T], ix: &BrickIndexer, out: &mut [T]) -> ());

/// [`rows_from_morton_body`] on `isa` (capped at the CPU's). `out` holds the brick's voxels.
pub(super) fn rows_from_morton<T: bytemuck::Pod>(isa: Isa, brick: &[T], ix: &BrickIndexer, out: &mut [T]) {
    assert!(ix.is_full() && ix.extent().iter().all(|e| e % 2 == 0) && out.len() == ix.voxels());
    dispatch!(isa, rows_from_morton_avx2, rows_from_morton_body, (brick, ix, out))
}

/// Where [`morton_from_rows`] reads: a row-major box `data` with rows `row` voxels apart and
/// planes `plane` apart, and per brick the offset of its voxel (0, 0, 0) in it.
pub(super) struct RowBox<'a, T> {
    pub data: &'a [T],
    pub row: usize,
    pub plane: usize,
    pub starts: &'a [usize],
}

/// Full Morton bricks (`ix`, even extents) from a row-major box: `outs[b]` gets the brick at
/// `src.starts[b]`. A pair of rows of every brick at a time, so bricks side by side along x read
/// the box's rows in long runs (the hardware prefetcher follows them; brick by brick, each
/// brick's rows are short and far apart, and the loads wait on memory). The inverse of
/// [`rows_from_morton`].
#[inline(always)]
fn morton_from_rows_body<T: bytemuck::Pod>(src: &RowBox<'_, T>, ix: &BrickIndexer, outs: &mut [&mut [T]]) {
    let [ex, ey, ez] = ix.extent().map(|e| e as usize);
    let quads = ex - ex % 4;
    let row = |b: usize, v: usize, w: usize| &src.data[src.starts[b] + w * src.plane + v * src.row..][..ex];
    let row_bytes = ex * std::mem::size_of::<T>();
    for w in (0..ez).step_by(2) {
        for v in (0..ey).step_by(2) {
            // The four rows of each brick the next pair of rows reads: each is a new page of a
            // large box, which the hardware prefetcher does not cross into.
            let next = if v + 2 < ey {
                Some((v + 2, w))
            } else {
                (w + 2 < ez).then_some((0, w + 2))
            };
            if let Some((nv, nw)) = next {
                for &start in src.starts {
                    for (dv, dw) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                        let at = start + (nw + dw) * src.plane + (nv + dv) * src.row;
                        let p = src.data.as_ptr().wrapping_add(at).cast::<u8>();
                        for byte in (0..row_bytes).step_by(64) {
                            prefetch(p.wrapping_add(byte));
                        }
                    }
                }
            }
            let base = ix.y()[v] + ix.z()[w];
            for (b, out) in outs.iter_mut().enumerate() {
                let (r00, r10, r01, r11) = (row(b, v, w), row(b, v + 1, w), row(b, v, w + 1), row(b, v + 1, w + 1));
                for u in (0..quads).step_by(4) {
                    let o = (base + ix.x()[u]) as usize;
                    let (a, b, c, d) = (&r00[u..u + 4], &r10[u..u + 4], &r01[u..u + 4], &r11[u..u + 4]);
                    out[o..o + 16].copy_from_slice(&[
                        a[0], a[1], b[0], b[1], c[0], c[1], d[0], d[1], a[2], a[3], b[2], b[3], c[2], c[3], d[2], d[3],
                    ]);
                }
                for u in (quads..ex).step_by(2) {
                    let o = (base + ix.x()[u]) as usize;
                    out[o..o + 8].copy_from_slice(&[
                        r00[u],
                        r00[u + 1],
                        r10[u],
                        r10[u + 1],
                        r01[u],
                        r01[u + 1],
                        r11[u],
                        r11[u + 1],
                    ]);
                }
            }
        }
    }
}

/// Asks the CPU to start loading the cache line at `p`: a hint, which never faults and changes
/// nothing a program can observe, so any address will do.
#[inline(always)]
fn prefetch(p: *const u8) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: PREFETCHT0 (SSE, in every x86_64 CPU) reads nothing architecturally and cannot
    // fault, whatever `p` points to.
    unsafe {
        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(p.cast())
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

avx2_entry!(morton_from_rows_avx2, morton_from_rows_body, <T: bytemuck::Pod>,
    (src: &RowBox<'_, T>, ix: &BrickIndexer, outs: &mut [&mut [T]]) -> ());

/// [`morton_from_rows_body`] on `isa` (capped at the CPU's). `outs` holds one brick per start
/// of `src`, each `ix.voxels()` long.
pub(super) fn morton_from_rows<T: bytemuck::Pod>(
    isa: Isa,
    src: &RowBox<'_, T>,
    ix: &BrickIndexer,
    outs: &mut [&mut [T]],
) {
    assert!(
        ix.is_full()
            && ix.extent().iter().all(|e| e % 2 == 0)
            && outs.len() == src.starts.len()
            && outs.iter().all(|o| o.len() == ix.voxels())
    );
    dispatch!(isa, morton_from_rows_avx2, morton_from_rows_body, (src, ix, outs))
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;
    use voxcast_format::Layout;

    /// The instruction sets of the converter's loops this CPU runs, saying which it skips (under
    /// CI=true a missing one fails instead).
    pub(in crate::convert) fn runnable_isas() -> Vec<Isa> {
        if !Isa::Avx2.supported() {
            let why = "the converter's AVX2 loops (this CPU lacks AVX2)";
            assert!(
                std::env::var("CI").as_deref() != Ok("true"),
                "not skipped under CI=true: {why}"
            );
            eprintln!("skipped: {why}");
        }
        [Isa::Portable, Isa::Avx2]
            .into_iter()
            .filter(|i| i.supported())
            .collect()
    }

    /// Both Morton reorders on every instruction set this CPU runs, against the indexer's
    /// tables voxel by voxel, and each the inverse of the other.
    #[test]
    fn the_morton_reorders_follow_the_indexer_and_invert_each_other() {
        for edge in [16u32, 32, 64] {
            let ix = BrickIndexer::new(edge, Layout::Morton);
            let e = edge as usize;
            let rows: Vec<u16> = (0..e * e * e)
                .map(|i| (i as u16).wrapping_mul(40503) ^ (i >> 16) as u16)
                .collect();
            for isa in runnable_isas() {
                // Three bricks side by side in one box (3e wide), each brick's voxels the same
                // rows shifted by its index.
                let mut wide = vec![0u16; 3 * e * e * e];
                for (i, v) in rows.iter().enumerate() {
                    for b in 0..3 {
                        wide[(i / e) * 3 * e + b * e + i % e] = v ^ b as u16;
                    }
                }
                let src = RowBox {
                    data: &wide,
                    row: 3 * e,
                    plane: 3 * e * e,
                    starts: &[0, e, 2 * e],
                };
                let mut bricks = vec![vec![0u16; ix.voxels()]; 3];
                let mut outs: Vec<&mut [u16]> = bricks.iter_mut().map(|b| b.as_mut_slice()).collect();
                morton_from_rows(isa, &src, &ix, &mut outs);
                for (b, other) in bricks.iter().enumerate().skip(1) {
                    assert!(
                        other.iter().zip(&bricks[0]).all(|(x, y)| *x == y ^ b as u16),
                        "{isa:?} edge {edge}: brick {b} of a row differs from the first"
                    );
                }
                let brick = &bricks[0];
                for w in 0..e {
                    for v in 0..e {
                        for u in 0..e {
                            let at = (ix.x()[u] + ix.y()[v] + ix.z()[w]) as usize;
                            assert_eq!(
                                brick[at],
                                rows[(w * e + v) * e + u],
                                "{isa:?} edge {edge} at {u},{v},{w}"
                            );
                        }
                    }
                }
                let mut back = vec![0u16; ix.voxels()];
                rows_from_morton(isa, brick, &ix, &mut back);
                assert!(
                    back == rows,
                    "{isa:?} edge {edge}: rows_from_morton does not invert morton_from_rows"
                );
            }
        }
    }

    /// The x pass finds the regular run of a tap table (clamped ends excluded) and gives the
    /// table's sums with or without it.
    #[test]
    fn the_regular_x_taps_give_the_tables_sums() {
        // Coarse voxels 0..5 of a fine row of 9, clamped at both faces: taps 2j-1, 2j, 2j+1.
        let table: Vec<[usize; 3]> = (0..5i64)
            .map(|j| [-1i64, 0, 1].map(|d| (2 * j + d).clamp(0, 8) as usize))
            .collect();
        let x = XTaps::new(&table);
        assert_eq!(x.regular, Some((1, 4, 1)));
        let row: Vec<u16> = vec![5, 900, 7, 65535, 0, 13, 40000, 2, 9];
        let sums = |taps: &XTaps<'_>| {
            let mut out = vec![0i32; 5];
            x_pass_body(&row, 9, taps, &mut out, &mut Vec::new());
            out
        };
        let want: Vec<i32> = table
            .iter()
            .map(|t| row[t[0]] as i32 + 2 * row[t[1]] as i32 + row[t[2]] as i32)
            .collect();
        assert_eq!(sums(&x), want);
        assert_eq!(
            sums(&XTaps {
                table: &table,
                regular: None
            }),
            want
        );
        // A table that is not the filter's (an axis not halved) has no regular run.
        let same: Vec<[usize; 3]> = (0..4).map(|j| [j; 3]).collect();
        assert_eq!(XTaps::new(&same).regular, None);
    }
}
