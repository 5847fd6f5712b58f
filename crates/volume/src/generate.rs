//! Deterministic synthetic volumes of any size, for tests and benchmarks.
//!
//! The principal type is a [`Generator`]: a pure function from voxel coordinates to a value, so
//! any part of a volume can be computed on its own, by any thread, in any order, and always gives
//! the same bits for the same kind, dimensions, type and seed. It is also a [`VolumeSource`], so
//! it can be converted without ever being written as a raw file. [`generate`] writes it as a raw
//! file (x fastest, little-endian) in parallel z-slabs, never holding the whole volume.
//!
//! Kinds ([`Kind`]):
//! * `ct`: sparse, CT-like. Ellipsoidal objects (a body with a textured skin, organs inside it,
//!   hollow bone-like shells, small beads outside) in empty space of value exactly 0. Interiors
//!   are exactly constant; boundaries carry voxel-scale detail (a value-noise perturbation of
//!   about two voxels). Seeded layout.
//! * `em`: dense, electron-microscopy-like noise: two octaves of value noise plus white noise,
//!   never 0 and never constant over a brick. Seeded.
//! * `ml`: the Marschner-Lobb test signal (f_M = 6, alpha = 0.25) over `[-1,1]^3`. Ignores the seed.
//! * `sparse`: a few (4) small `ct` phantoms, edges 1/16 to 1/28 of the smallest dimension, at
//!   seeded positions in a background of exactly 0: almost all of a large volume is constant.
//!
//! `ct` and `sparse` know where their background is: a box farther than a few voxels from
//! every object is constant 0 ([`VolumeSource::constant_box`]), so converting them skips it.
//!
//! Every kind produces a normalized value `v` in `[0, 1]`, stored as `round(v * max)` for integer
//! types (`max` the type's largest value, so 0 stays 0 for signed types too) and `v` for `f32`.
//!
//! ```
//! use voxcast_volume::generate::{Generator, Kind};
//! use voxcast_volume::format::DType;
//! let g = Generator::new(Kind::Ct, [64, 48, 32], DType::U16, 7).unwrap();
//! assert_eq!(g.voxel(0, 0, 0), 0.0); // corners are empty space
//! ```

use crate::{VolumeError, VolumeSource};
use rayon::prelude::*;
use std::fs::OpenOptions;
use std::os::unix::fs::FileExt;
use std::path::Path;
use std::str::FromStr;
use voxcast_format::DType;

/// Which synthetic volume to make.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Kind {
    /// Sparse CT-like objects in empty space.
    Ct,
    /// Dense noise with no empty space.
    Em,
    /// The Marschner-Lobb test signal.
    Ml,
    /// A few small CT-like phantoms in a large empty volume.
    Sparse,
}

impl Kind {
    /// Every kind.
    pub const ALL: [Kind; 4] = [Kind::Ct, Kind::Em, Kind::Ml, Kind::Sparse];

    /// The name used on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            Kind::Ct => "ct",
            Kind::Em => "em",
            Kind::Ml => "ml",
            Kind::Sparse => "sparse",
        }
    }
}

impl FromStr for Kind {
    type Err = VolumeError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Kind::ALL
            .into_iter()
            .find(|k| k.name() == s.to_ascii_lowercase())
            .ok_or_else(|| VolumeError::Invalid(format!("unknown volume kind '{s}' (expected ct, em, ml or sparse)")))
    }
}

impl std::fmt::Display for Kind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// SplitMix64 finalizer: a good 64-bit mix.
#[inline(always)]
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
    z ^ (z >> 31)
}

/// A uniform value in `[0, 1)` for an integer lattice point.
#[inline(always)]
fn hash01(x: i64, y: i64, z: i64, seed: u64) -> f64 {
    let h = mix(seed ^ mix((x as u64).wrapping_mul(0x9e3779b97f4a7c15) ^ mix((y as u64) ^ mix(z as u64))));
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Smooth value noise in `[0, 1]` at point `p` (lattice spacing 1).
fn value_noise(p: [f64; 3], seed: u64) -> f64 {
    let i = p.map(|v| v.floor());
    let f = [0, 1, 2].map(|a| {
        let t = p[a] - i[a];
        t * t * (3.0 - 2.0 * t)
    });
    let (x, y, z) = (i[0] as i64, i[1] as i64, i[2] as i64);
    let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
    let h = |dx, dy, dz| hash01(x + dx, y + dy, z + dz, seed);
    let c00 = lerp(h(0, 0, 0), h(1, 0, 0), f[0]);
    let c10 = lerp(h(0, 1, 0), h(1, 1, 0), f[0]);
    let c01 = lerp(h(0, 0, 1), h(1, 0, 1), f[0]);
    let c11 = lerp(h(0, 1, 1), h(1, 1, 1), f[0]);
    lerp(lerp(c00, c10, f[1]), lerp(c01, c11, f[1]), f[2])
}

/// One ellipsoid of the `ct` phantom, in voxel coordinates.
#[derive(Debug, Clone)]
struct Object {
    center: [f64; 3],
    radii: [f64; 3],
    value: f64,
    /// Hollow: only `1 - shell <= d <= 1` is inside (d the normalized ellipsoid distance).
    shell: Option<f64>,
    /// Textured skin: `1 - skin <= d <= 1` gets noise around `value`.
    skin: Option<f64>,
    /// Half-width, in `d`, of the band where the boundary perturbation is evaluated.
    band: f64,
    /// Perturbation amplitude in `d` (about two voxels).
    amp: f64,
}

/// A deterministic synthetic volume: a pure function of the voxel coordinates.
#[derive(Debug, Clone)]
pub struct Generator {
    kind: Kind,
    dims: [u64; 3],
    dtype: DType,
    seed: u64,
    objects: Vec<Object>,
    /// Per object, the voxel box outside which it leaves the background alone (lo, hi inclusive).
    reach: Vec<([f64; 3], [f64; 3])>,
}

impl Generator {
    /// A generator of `kind` for a `dims` volume of `dtype`. Fails on zero or overflowing dims.
    pub fn new(kind: Kind, dims: [u64; 3], dtype: DType, seed: u64) -> Result<Generator, VolumeError> {
        crate::source::raw_len(dims, dtype, 0)?;
        let objects = match kind {
            Kind::Ct => ct_objects(dims, seed),
            Kind::Sparse => sparse_objects(dims, seed),
            Kind::Em | Kind::Ml => Vec::new(),
        };
        // `ct_row` evaluates an object only where the normalized distance is within
        // `1 + band` (x rounded out by a voxel each side): two voxels of margin cover that.
        let reach = objects
            .iter()
            .map(|o| {
                let r = o.radii.map(|r| r * (1.0 + o.band) + 2.0);
                (
                    [0, 1, 2].map(|a| o.center[a] - r[a]),
                    [0, 1, 2].map(|a| o.center[a] + r[a]),
                )
            })
            .collect();
        Ok(Generator {
            kind,
            dims,
            dtype,
            seed,
            objects,
            reach,
        })
    }

    /// The kind of volume.
    pub fn kind(&self) -> Kind {
        self.kind
    }

    /// The normalized value in `[0, 1]` at voxel (x, y, z), before quantization to the type.
    pub fn value(&self, x: u64, y: u64, z: u64) -> f64 {
        let mut v = [0.0];
        self.row(y, z, x, &mut v);
        v[0]
    }

    /// The stored voxel value at (x, y, z), as f64 (after quantization to the type).
    pub fn voxel(&self, x: u64, y: u64, z: u64) -> f64 {
        self.quantize(self.value(x, y, z))
    }

    fn quantize(&self, v: f64) -> f64 {
        match self.dtype.type_range() {
            Some((_, hi)) => (v * hi).round().clamp(0.0, hi),
            None => v as f32 as f64,
        }
    }

    /// Normalized values of voxels `x0 .. x0 + out.len()` of row (y, z).
    fn row(&self, y: u64, z: u64, x0: u64, out: &mut [f64]) {
        match self.kind {
            Kind::Ct | Kind::Sparse => self.ct_row(y, z, x0, out),
            Kind::Em => {
                for (i, o) in out.iter_mut().enumerate() {
                    let p = [(x0 + i as u64) as f64, y as f64, z as f64];
                    let n1 = value_noise(p.map(|v| v / 16.0), self.seed);
                    let n2 = value_noise(p.map(|v| v / 4.0), self.seed ^ 0x5555);
                    let w = hash01(p[0] as i64, p[1] as i64, p[2] as i64, self.seed ^ 0xaaaa);
                    *o = 0.15 + 0.45 * n1 + 0.25 * n2 + 0.15 * w;
                }
            }
            Kind::Ml => {
                let n = |a: usize, i: u64| {
                    if self.dims[a] > 1 {
                        2.0 * i as f64 / (self.dims[a] - 1) as f64 - 1.0
                    } else {
                        0.0
                    }
                };
                let (yy, zz) = (n(1, y), n(2, z));
                let (fm, alpha) = (6.0, 0.25);
                let pi = std::f64::consts::PI;
                for (i, o) in out.iter_mut().enumerate() {
                    let xx = n(0, x0 + i as u64);
                    let r = (xx * xx + yy * yy).sqrt();
                    let rho_r = (2.0 * pi * fm * (pi * r / 2.0).cos()).cos();
                    *o =
                        ((1.0 - (pi * zz / 2.0).sin() + alpha * (1.0 + rho_r)) / (2.0 * (1.0 + alpha))).clamp(0.0, 1.0);
                }
            }
        }
    }

    fn ct_row(&self, y: u64, z: u64, x0: u64, out: &mut [f64]) {
        out.fill(0.0);
        let (yf, zf) = (y as f64, z as f64);
        let x_end = x0 + out.len() as u64;
        // Painter's order: later objects overwrite earlier ones.
        for o in &self.objects {
            let dy = (yf - o.center[1]) / o.radii[1];
            let dz = (zf - o.center[2]) / o.radii[2];
            let reach = 1.0 + o.band;
            let rest = reach * reach - dy * dy - dz * dz;
            if rest < 0.0 {
                continue;
            }
            // Only the x-range where the row can touch the object.
            let half = rest.sqrt() * o.radii[0];
            let lo = ((o.center[0] - half).floor().max(0.0) as u64).max(x0);
            let hi = ((o.center[0] + half).ceil().max(0.0) as u64 + 1).min(x_end);
            for x in lo..hi {
                let dx = (x as f64 - o.center[0]) / o.radii[0];
                let mut d = (dx * dx + dy * dy + dz * dz).sqrt();
                if (d - 1.0).abs() <= o.band {
                    // Near the boundary: perturb it by about two voxels of value noise.
                    let p = [x as f64 / 3.0, yf / 3.0, zf / 3.0];
                    d += o.amp * (2.0 * value_noise(p, self.seed ^ 0x77) - 1.0);
                }
                if d > 1.0 || o.shell.is_some_and(|s| d < 1.0 - s) {
                    continue;
                }
                let mut v = o.value;
                if let Some(skin) = o.skin {
                    if d >= 1.0 - skin {
                        let p = [x as f64 / 2.0, yf / 2.0, zf / 2.0];
                        v += 0.15 * value_noise(p, self.seed ^ 0x99);
                    }
                }
                out[(x - x0) as usize] = v;
            }
        }
    }

    /// Write voxels `[x0, x0+nx) x [y0, y0+ny) x {z}` as little-endian bytes of the type into `out`.
    pub fn fill_rows(&self, z: u64, y0: u64, ny: u64, x0: u64, nx: u64, out: &mut [u8]) {
        let vs = self.dtype.size();
        let mut row = vec![0f64; nx as usize];
        for (j, chunk) in out.chunks_exact_mut(nx as usize * vs).take(ny as usize).enumerate() {
            self.row(y0 + j as u64, z, x0, &mut row);
            for (v, o) in row.iter().zip(chunk.chunks_exact_mut(vs)) {
                let q = self.quantize(*v);
                match self.dtype {
                    DType::U8 => o[0] = q as u8,
                    DType::I8 => o[0] = q as i8 as u8,
                    DType::U16 => o.copy_from_slice(&(q as u16).to_le_bytes()),
                    DType::I16 => o.copy_from_slice(&(q as i16).to_le_bytes()),
                    DType::U32 => o.copy_from_slice(&(q as u32).to_le_bytes()),
                    DType::F32 => o.copy_from_slice(&(q as f32).to_le_bytes()),
                }
            }
        }
    }
}

/// The `sparse` kind's objects: four `ct` phantoms of different sizes at seeded positions.
fn sparse_objects(dims: [u64; 3], seed: u64) -> Vec<Object> {
    let mut state = mix(seed.wrapping_add(0x5eed_5a5e));
    let mut rnd = move || {
        state = mix(state.wrapping_add(0x9e3779b97f4a7c15));
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let small = *dims.iter().min().unwrap_or(&1) as f64;
    let mut objs = Vec::new();
    for (k, div) in [16.0, 20.0, 24.0, 28.0].into_iter().enumerate() {
        let edge = (small / div).max(8.0).floor() as u64;
        // The phantom's corner, so it lies inside the volume (or from 0 when it cannot).
        let corner = dims.map(|d| {
            let room = d.saturating_sub(edge) as f64;
            (room * (0.15 + 0.7 * rnd())).floor()
        });
        for mut o in ct_objects([edge; 3], seed.wrapping_add(k as u64 + 1)) {
            for (c, k) in o.center.iter_mut().zip(corner) {
                *c += k;
            }
            objs.push(o);
        }
    }
    objs
}

/// The `ct` phantom's objects for `dims`, from `seed`.
fn ct_objects(dims: [u64; 3], seed: u64) -> Vec<Object> {
    let mut state = mix(seed.wrapping_add(0x1234_5678));
    let mut rnd = move || {
        state = mix(state.wrapping_add(0x9e3779b97f4a7c15));
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let ext = dims.map(|d| (d.max(2) - 1) as f64);
    let mut objs = Vec::new();
    let mut push = |c: [f64; 3], r: [f64; 3], value: f64, shell: Option<f64>, skin: Option<f64>| {
        let radii = [0, 1, 2].map(|a| (r[a] * ext[a]).max(0.75));
        let mean = (radii[0] + radii[1] + radii[2]) / 3.0;
        let amp = 2.0 / mean;
        objs.push(Object {
            center: [0, 1, 2].map(|a| c[a] * ext[a]),
            radii,
            value,
            shell: shell.map(|s| s.max(1.5 / mean)),
            skin: skin.map(|s| s.max(1.5 / mean)),
            band: amp * 1.01,
            amp,
        });
    };
    // The body: a large ellipsoid with a textured skin.
    let jitter = |r: f64, f: &mut dyn FnMut() -> f64| r * (0.9 + 0.2 * f());
    let body_r = [jitter(0.40, &mut rnd), jitter(0.34, &mut rnd), jitter(0.38, &mut rnd)];
    push([0.5, 0.5, 0.5], body_r, 0.25, None, Some(0.04));
    // Organs inside the body.
    for k in 0..6 {
        let c = [0, 1, 2].map(|a| 0.5 + (rnd() - 0.5) * body_r[a]);
        let r = 0.05 + 0.07 * rnd();
        push(
            c,
            [r, r * (0.8 + 0.4 * rnd()), r * (0.8 + 0.4 * rnd())],
            0.35 + 0.05 * k as f64,
            None,
            None,
        );
    }
    // Hollow bone-like shells.
    for _ in 0..3 {
        let c = [0, 1, 2].map(|a| 0.5 + (rnd() - 0.5) * body_r[a]);
        let r = 0.06 + 0.05 * rnd();
        push(c, [r, r, r * 1.6], 0.9, Some(0.25), None);
    }
    // Beads in the empty space around the body, near the corners of the box.
    for k in 0..8 {
        let c = [0, 1, 2].map(|a| {
            if (k >> a) & 1 == 0 {
                0.06 + 0.04 * rnd()
            } else {
                0.90 + 0.04 * rnd()
            }
        });
        let r = 0.02 + 0.02 * rnd();
        push(c, [r, r, r], 0.7, None, None);
    }
    objs
}

impl VolumeSource for Generator {
    fn dims(&self) -> [u64; 3] {
        self.dims
    }
    fn dtype(&self) -> DType {
        self.dtype
    }
    fn input_bytes(&self) -> u64 {
        self.dims.iter().product::<u64>() * self.dtype.size() as u64
    }
    fn constant_box(&self, origin: [u64; 3], size: [u64; 3]) -> Option<Vec<u8>> {
        if !matches!(self.kind, Kind::Ct | Kind::Sparse) {
            return None;
        }
        let lo = origin.map(|o| o as f64);
        let hi = [0, 1, 2].map(|a| (origin[a] + size[a] - 1) as f64);
        let touches = |(rlo, rhi): &([f64; 3], [f64; 3])| (0..3).all(|a| lo[a] <= rhi[a] && hi[a] >= rlo[a]);
        // The background is 0 in every type (a normalized 0 quantizes to 0).
        (!self.reach.iter().any(touches)).then(|| vec![0u8; self.dtype.size()])
    }
    fn read_box(&self, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> Result<(), VolumeError> {
        let plane = (size[0] * size[1]) as usize * self.dtype.size();
        out.par_chunks_mut(plane).enumerate().for_each(|(k, p)| {
            self.fill_rows(origin[2] + k as u64, origin[1], size[1], origin[0], size[0], p);
        });
        Ok(())
    }
}

/// Bytes per parallel work unit of [`generate`].
const UNIT_BYTES: u64 = 8 << 20;

/// Write a synthetic volume as a raw file at `out_path` (x fastest, little-endian), in parallel
/// pieces of at most 8 MiB, under a temporary name that is renamed into place when complete.
/// Returns the bytes written.
pub fn generate(kind: Kind, dims: [u64; 3], dtype: DType, seed: u64, out_path: &Path) -> Result<u64, VolumeError> {
    let g = Generator::new(kind, dims, dtype, seed)?;
    let total = crate::source::raw_len(dims, dtype, 0)?;
    let vs = dtype.size() as u64;
    let [w, h, d] = dims;
    // Work units: (z, y0, ny, x0, nx), each a few MiB, rows split when one row is larger.
    let row_bytes = w * vs;
    let (ny_unit, nx_unit) = if row_bytes <= UNIT_BYTES {
        ((UNIT_BYTES / row_bytes).min(h), w)
    } else {
        (1, (UNIT_BYTES / vs).max(1))
    };
    let mut units = Vec::new();
    for z in 0..d {
        for y0 in (0..h).step_by(ny_unit as usize) {
            for x0 in (0..w).step_by(nx_unit as usize) {
                units.push((z, y0, ny_unit.min(h - y0), x0, nx_unit.min(w - x0)));
            }
        }
    }
    let name = out_path
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| VolumeError::Invalid(format!("output path {} has no file name", out_path.display())))?;
    let tmp = out_path.with_file_name(format!(".{name}.voxcast-tmp-{}-gen", std::process::id()));
    let file = OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .open(&tmp)
        .map_err(|e| VolumeError::Invalid(format!("cannot write {}: {e}", out_path.display())))?;
    let cleanup = |e: VolumeError| {
        let _ = std::fs::remove_file(&tmp);
        e
    };
    units
        .par_iter()
        .try_for_each_init(Vec::new, |buf: &mut Vec<u8>, &(z, y0, ny, x0, nx)| {
            buf.resize((ny * nx * vs) as usize, 0);
            g.fill_rows(z, y0, ny, x0, nx, buf);
            let off = ((z * h + y0) * w + x0) * vs;
            // A unit is whole rows (contiguous) or a piece of one row: one write either way.
            file.write_all_at(buf, off).map_err(VolumeError::io(&tmp))
        })
        .map_err(cleanup)?;
    file.sync_all().map_err(VolumeError::io(&tmp)).map_err(cleanup)?;
    std::fs::rename(&tmp, out_path)
        .map_err(VolumeError::io(out_path))
        .map_err(cleanup)?;
    Ok(total)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ct_is_sparse_with_constant_interior() {
        let g = Generator::new(Kind::Ct, [100, 90, 80], DType::U16, 1).unwrap();
        assert_eq!(g.voxel(0, 0, 0), 0.0);
        assert_eq!(g.voxel(99, 89, 79), 0.0);
        let zeros = (0..80)
            .flat_map(|z| (0..90).map(move |y| (y, z)))
            .filter(|&(y, z)| g.voxel(50, y, z) == 0.0)
            .count();
        assert!(zeros > 0 && zeros < 90 * 80);
    }

    #[test]
    fn em_is_dense() {
        let g = Generator::new(Kind::Em, [40, 40, 40], DType::U8, 3).unwrap();
        for z in 0..40 {
            assert!(g.voxel(z, 39 - z, z) > 0.0);
        }
    }

    #[test]
    fn ml_matches_the_formula_at_the_centre() {
        // At x = y = z = 0: r = 0, rho_r = cos(2 pi 6) = 1, so (1 - 0 + 0.25 * 2) / 2.5 = 0.6.
        let g = Generator::new(Kind::Ml, [41, 41, 41], DType::F32, 0).unwrap();
        assert!((g.value(20, 20, 20) - 0.6).abs() < 1e-12);
        // At z = 1 (top): sin(pi/2) = 1 so the value is alpha (1 + rho_r) / 2.5 <= 0.2.
        assert!(g.value(20, 20, 40) <= 0.2 + 1e-12);
    }

    #[test]
    fn generation_is_deterministic_and_seeded() {
        let a = Generator::new(Kind::Ct, [50, 50, 50], DType::U8, 5).unwrap();
        let b = Generator::new(Kind::Ct, [50, 50, 50], DType::U8, 5).unwrap();
        let c = Generator::new(Kind::Ct, [50, 50, 50], DType::U8, 6).unwrap();
        let mut diff = 0;
        for i in 0..50 {
            assert_eq!(a.voxel(i, 25, 25), b.voxel(i, 25, 25));
            diff += (a.voxel(i, 25, i) != c.voxel(i, 25, i)) as usize;
        }
        assert!(diff > 0, "seeds 5 and 6 gave the same diagonal");
    }

    #[test]
    fn kinds_parse() {
        for k in Kind::ALL {
            assert_eq!(k.name().parse::<Kind>().unwrap(), k);
        }
        assert!("mri".parse::<Kind>().is_err());
    }
}
