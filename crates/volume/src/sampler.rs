//! Scalar trilinear samplers (thesis section 5.1): by brick handle with denormalized (brick-local)
//! coordinates, and by level with index-space or normalized coordinates.

use crate::{Brick, RawVolume, TreeVolume};
use voxcast_format::{BrickIndexer, Voxel};

/// Trilinear sample of a stored brick at brick-local coordinates `p` in `[0, B-1]^3`. `ix` is
/// the brick's own indexer (for an edge brick, reads past its extent return the last valid
/// voxel, so the result is the same as from a brick padded by replication). Coordinates are
/// clamped to the brick's cells; a NaN coordinate reads cell 0.
///
/// # Panics
/// When `brick` is not `ix.edge()` or `data` holds fewer than `ix.voxels()` voxels.
#[inline(always)]
pub fn sample_brick<T: Voxel>(data: &[T], ix: &BrickIndexer, brick: usize, p: [f32; 3]) -> f32 {
    assert!(
        ix.edge() as usize == brick && data.len() >= ix.voxels(),
        "brick and indexer disagree"
    );
    // SAFETY: the contract, checked just above.
    unsafe { sample_brick_unchecked(data, ix, p) }
}

/// [`sample_brick`] without its checks: the scalar trilinear sample, written once (the vector
/// one is [`crate::lanes::trilinear`]).
///
/// # Safety
/// `data.len() >= ix.voxels()`. (Then every read is in bounds: cells are clamped to
/// `[0, B-2]`, so `u + 1` etc. index the indexer's `B`-entry tables, and every sum of one entry
/// per table is below `ix.voxels()`, the [`BrickIndexer`] invariant.)
#[inline(always)]
pub unsafe fn sample_brick_unchecked<T: Voxel>(data: &[T], ix: &BrickIndexer, p: [f32; 3]) -> f32 {
    let max = (ix.edge() - 2) as f32;
    // Clamp, then truncate: the floor of the clamped value (no libm call where the target
    // lacks SSE4.1). A NaN coordinate clamps to NaN, which casts to cell 0.
    let c = p.map(|v| v.clamp(0.0, max) as u32 as f32);
    let f = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
    let (u, v, w) = (c[0] as usize, c[1] as usize, c[2] as usize);
    let (x0, x1) = (*ix.x().get_unchecked(u), *ix.x().get_unchecked(u + 1));
    let (y0, y1) = (*ix.y().get_unchecked(v), *ix.y().get_unchecked(v + 1));
    let (z0, z1) = (*ix.z().get_unchecked(w), *ix.z().get_unchecked(w + 1));
    let at = |i: u32| data.get_unchecked(i as usize).to_f32();
    let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
    let c00 = lerp(at(x0 + y0 + z0), at(x1 + y0 + z0), f[0]);
    let c10 = lerp(at(x0 + y1 + z0), at(x1 + y1 + z0), f[0]);
    let c01 = lerp(at(x0 + y0 + z1), at(x1 + y0 + z1), f[0]);
    let c11 = lerp(at(x0 + y1 + z1), at(x1 + y1 + z1), f[0]);
    lerp(lerp(c00, c10, f[1]), lerp(c01, c11, f[1]), f[2])
}

/// Sample a brick (stored or constant) at brick-local coordinates.
#[inline(always)]
pub fn sample_brick_ref<T: Voxel>(brick: Brick<'_, T>, edge: usize, p: [f32; 3]) -> f32 {
    match brick {
        Brick::Stored(d, ix) => sample_brick(d, ix, edge, p),
        Brick::Constant(v) => v,
    }
}

impl TreeVolume {
    /// The brick holding level-0 index-space point `p` at level `level`, and `p` in that brick's
    /// local (denormalized) coordinates. `p` is clamped to the volume. O(1).
    #[inline]
    pub fn locate(&self, level: usize, p: [f32; 3]) -> (usize, [f32; 3]) {
        let g = self.geometry();
        let lg = g.level(level);
        let d0 = g.dims();
        let scale = 1.0 / (1u64 << level) as f32;
        let cells = (g.brick() - 1) as f32;
        let mut b = [0u64; 3];
        let mut local = [0f32; 3];
        for a in 0..3 {
            let q = p[a].clamp(0.0, (d0[a] - 1) as f32) * scale;
            let bi = ((q / cells) as u64).min(lg.bricks[a] - 1);
            b[a] = bi;
            local[a] = (q - bi as f32 * cells).clamp(0.0, cells);
        }
        (g.node_index(level, b) as usize, local)
    }

    /// Trilinear sample at level-0 index-space point `p`, from the bricks of `level`.
    /// `T` must be the dataset's voxel type.
    #[inline]
    pub fn sample<T: Voxel>(&self, level: usize, p: [f32; 3]) -> f32 {
        let (node, local) = self.locate(level, p);
        sample_brick_ref(self.brick::<T>(node), self.geometry().brick() as usize, local)
    }

    /// Trilinear sample at normalized coordinates `n` in `[0,1]^3` (0 = first voxel, 1 = last).
    #[inline]
    pub fn sample_normalized<T: Voxel>(&self, level: usize, n: [f32; 3]) -> f32 {
        let d = self.geometry().dims();
        self.sample::<T>(level, [0, 1, 2].map(|a| n[a] * (d[a] - 1) as f32))
    }
}

impl RawVolume {
    /// Trilinear sample at index-space point `p` (clamped to the volume).
    /// `T` must be the file's voxel type.
    #[inline]
    pub fn sample<T: Voxel>(&self, p: [f32; 3]) -> f32 {
        let v: &[T] = self.voxels();
        let d = self.dims();
        let mut c = [0usize; 3];
        let mut f = [0f32; 3];
        for a in 0..3 {
            let n = d[a] as usize;
            let q = p[a].clamp(0.0, (n - 1) as f32);
            let i = (q.floor() as usize).min(n.saturating_sub(2));
            c[a] = i;
            f[a] = q - i as f32;
        }
        let sx = if d[0] > 1 { 1 } else { 0 };
        let sy = if d[1] > 1 { d[0] as usize } else { 0 };
        let sz = if d[2] > 1 { (d[0] * d[1]) as usize } else { 0 };
        let base = c[0] + d[0] as usize * (c[1] + d[1] as usize * c[2]);
        let at = |o: usize| v[base + o].to_f32();
        let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
        let c00 = lerp(at(0), at(sx), f[0]);
        let c10 = lerp(at(sy), at(sy + sx), f[0]);
        let c01 = lerp(at(sz), at(sz + sx), f[0]);
        let c11 = lerp(at(sz + sy), at(sz + sy + sx), f[0]);
        lerp(lerp(c00, c10, f[1]), lerp(c01, c11, f[1]), f[2])
    }
}
