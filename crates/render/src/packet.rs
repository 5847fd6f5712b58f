//! The shared types of the integrators: a packet of rays, the per-thread counters, the set of
//! nodes a frame touched, the sample grid and the compositing step. A leaf module: the
//! traversal (`trace`), the brick kernels (`kernel`), shading, the modes and the budget all use
//! it, and it uses none of them.

use crate::lanes::exp_neg;

/// Per-thread counters, merged into [`crate::RenderStats`].
#[derive(Debug, Clone, Default)]
pub(crate) struct Counters {
    pub samples: u64,
    pub level_samples: Vec<u64>,
    pub skipped: u64,
    pub homogeneous: u64,
    /// Per level: opacity spent there, summed over rays.
    pub level_opacity: Vec<f64>,
    /// Sum over rays of the squared error estimate (see [`crate::fidelity`]).
    pub err2: f64,
}

impl Counters {
    pub fn new(levels: usize) -> Counters {
        Counters {
            level_samples: vec![0; levels],
            level_opacity: vec![0.0; levels],
            ..Default::default()
        }
    }
    pub fn merge(&mut self, o: &Counters) {
        self.samples += o.samples;
        for (a, b) in self.level_samples.iter_mut().zip(&o.level_samples) {
            *a += b;
        }
        self.skipped += o.skipped;
        self.homogeneous += o.homogeneous;
        for (a, b) in self.level_opacity.iter_mut().zip(&o.level_opacity) {
            *a += b;
        }
        self.err2 += o.err2;
    }
}

pub(crate) use crate::sparse::NodeSet;

/// A packet of `N` rays in index space; `t` is world length along the ray.
pub(crate) struct Packet<const N: usize> {
    pub o: [[f32; N]; 3],
    pub d: [[f32; N]; 3],
    pub inv: [[f32; N]; 3],
    /// Entry into and exit from the volume box (the grid anchor is `t0`).
    pub t0: [f32; N],
    pub t1: [f32; N],
    /// The visible part `[v0, v1]` of `[t0, t1]`: clipping narrows it, traversal reads it.
    pub v0: [f32; N],
    pub v1: [f32; N],
    pub c: [[f32; N]; 3],
    pub trans: [f32; N],
    /// The ray's error estimate: opacity spent at coarse levels times the value spread of the
    /// finer data there (see [`crate::fidelity`]).
    pub err: [f32; N],
}

impl<const N: usize> Packet<N> {
    pub fn new() -> Self {
        Packet {
            o: [[0.0; N]; 3],
            d: [[0.0; N]; 3],
            inv: [[0.0; N]; 3],
            t0: [0.0; N],
            t1: [-1.0; N],
            v0: [0.0; N],
            v1: [-1.0; N],
            c: [[0.0; N]; 3],
            trans: [1.0; N],
            err: [0.0; N],
        }
    }

    /// Set lane `i` from an index-space ray and clip it against the box `[0, hi]`.
    pub fn set(&mut self, i: usize, o: [f32; 3], d: [f32; 3], hi: [f32; 3]) {
        let mut t0 = 0f32;
        let mut t1 = f32::INFINITY;
        for a in 0..3 {
            // Nudge zero components so slabs never compute 0 * inf.
            let da = if d[a].abs() < 1e-20 {
                1e-20f32.copysign(d[a])
            } else {
                d[a]
            };
            let inv = 1.0 / da;
            self.o[a][i] = o[a];
            self.d[a][i] = da;
            self.inv[a][i] = inv;
            let (p, q) = ((0.0 - o[a]) * inv, (hi[a] - o[a]) * inv);
            t0 = t0.max(p.min(q));
            t1 = t1.min(p.max(q));
        }
        self.t0[i] = t0;
        self.t1[i] = t1;
        self.v0[i] = t0;
        self.v1[i] = t1;
    }

    /// Lane `i`'s interval inside box `[lo, hi]`, within its visible part (slab test).
    #[inline(always)]
    pub fn interval(&self, i: usize, lo: [f32; 3], hi: [f32; 3]) -> (f32, f32) {
        let (mut a, mut b) = (self.v0[i], self.v1[i]);
        for ax in 0..3 {
            let p = (lo[ax] - self.o[ax][i]) * self.inv[ax][i];
            let q = (hi[ax] - self.o[ax][i]) * self.inv[ax][i];
            a = a.max(p.min(q));
            b = b.min(p.max(q));
        }
        (a, b)
    }

    /// Lanes whose visible part is not empty.
    pub fn live_mask(&self) -> u64 {
        (0..N).filter(|&i| self.v0[i] < self.v1[i]).fold(0, |m, i| m | 1 << i)
    }

    /// The direction-sign octant of lane `i` (bit a set when component a is negative).
    pub fn sign(&self, i: usize) -> u8 {
        (0..3).fold(0, |s, a| s | (((self.d[a][i] < 0.0) as u8) << a))
    }
}

/// Composite one step of extinction/colour `e` over world length `len` into lane `i`.
#[inline(always)]
pub(crate) fn composite(c: &mut [f32; 3], trans: &mut f32, e: [f32; 4], len: f32) {
    let a = 1.0 - exp_neg(e[0] * len);
    let w = *trans * a;
    c[0] += w * e[1];
    c[1] += w * e[2];
    c[2] += w * e[3];
    *trans -= w;
}

/// Number of grid points `t0 + k h` (k >= 0 integer) in `[ta, tb)`, and the first of them.
#[inline(always)]
pub(crate) fn grid(t0: f32, h: f32, ta: f32, tb: f32) -> (f32, f32) {
    let k = ((ta - t0) / h).ceil().max(0.0);
    let mut first = t0 + k * h;
    if first < ta {
        first += h;
    }
    (first, ((tb - first) / h).ceil().max(0.0))
}
