//! The raw integrator (the thesis's baseline): rays straight through a row-major raw file at
//! full resolution, with the same sample grid, optics and termination as the tree integrator so
//! a lossless tree render and a raw render of the same data agree. The scalar renderer shades
//! one ray at a time; the SIMD and packlet renderers a horizontal vector of 16 (AVX-512) or 8
//! (AVX2) rays with gathers (volumes under 2 GiB; larger ones, and the portable instruction set,
//! fall back to one ray at a time).

use crate::camera::Camera;
use crate::error::RenderError;
use crate::image::Image;
use crate::kernel;
use crate::lanes::Isa;
use crate::packet::{composite, grid, Counters, Packet};
use crate::settings::{cancelled, value_range, RenderSettings, RendererKind};
use crate::space::Space;
use crate::stats::{finish_stats, LevelStats, RenderStats};
use crate::tiles::{run_tiles, with_pool};
use crate::transfer::{TfTables, TransferFunction};
use std::time::Instant;
use voxcast_format::{DType, Voxel};
use voxcast_volume::RawVolume;

/// Finite min and max of the voxels (`(+inf, -inf)` when there is none).
fn finite_range<T: Voxel>(v: &[T]) -> (f64, f64) {
    v.iter()
        .map(|x| x.to_f64())
        .filter(|x| x.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| (lo.min(x), hi.max(x)))
}

pub(crate) fn render<T: Voxel>(
    vol: &RawVolume,
    spacing: [f64; 3],
    camera: &Camera,
    tf: &TransferFunction,
    settings: &RenderSettings,
) -> Result<(Image, RenderStats), RenderError> {
    let start = Instant::now();
    let dims = vol.dims();
    let needs_data = settings.range.is_none() && tf.native_range.is_none() && T::DTYPE.is_float();
    let data = if needs_data {
        finite_range(vol.voxels::<T>())
    } else {
        (0.0, 0.0)
    };
    let range = value_range(settings, tf, T::DTYPE, data);
    let tables = TfTables::new(tf, range[0], range[1], settings.preintegration);
    let space = Space::new(dims, spacing, settings.step);
    let cam_frame = camera.frame();
    let (w, h) = (settings.width, settings.height);
    let (thr, dt, bg) = (settings.termination, space.dt, settings.background);
    let preint = settings.preintegration;
    let shade = |pixels: &[(u32, u32)], colors: &mut [[f32; 4]], cn: &mut Counters| {
        let (x, y) = pixels[0];
        let mut pk = Packet::<1>::new();
        if space.max_extent > 0.0 {
            let (o, d) = space.index_ray(&camera.ray_with(&cam_frame, x, y, w, h));
            pk.set(0, o, d, space.hi);
        }
        let (t0, t1) = (pk.t0[0], pk.t1[0]);
        let mut c = [0f32; 3];
        let mut trans = 1f32;
        if t0 < t1 {
            let at = |t: f32| vol.sample::<T>(std::array::from_fn(|a| pk.o[a][0] + t * pk.d[a][0]));
            let (mut next, _) = grid(t0, dt, t0, t1);
            let mut prev = t0;
            let mut sf = if preint { at(t0) } else { 0.0 };
            let mut samples = preint as u64;
            loop {
                let exit = next >= t1;
                if exit && !preint {
                    break;
                }
                let pos = if exit { t1 } else { next };
                let v = at(pos);
                samples += 1;
                let (e, len) = if preint {
                    (tables.preint(sf, v), pos - prev)
                } else {
                    (tables.point(v), dt)
                };
                composite(&mut c, &mut trans, e, len);
                sf = v;
                prev = pos;
                next += dt;
                if exit || trans < thr {
                    break;
                }
            }
            cn.samples += samples;
            cn.level_samples[0] += samples;
        }
        colors[0] = [c[0] + trans * bg[0], c[1] + trans * bg[1], c[2] + trans * bg[2], trans];
    };
    // The SIMD and packlet renderers shade horizontal packets of 16 (AVX-512) or 8 (AVX2) rays
    // in lockstep; everything else, one ray at a time.
    let isa = settings.isa.map(Isa::capped).unwrap_or_else(Isa::detect);
    let vector = settings.renderer != RendererKind::Scalar
        && kernel::raw_fits::<T>(dims)
        && match isa {
            Isa::Avx512 => true,
            Isa::Avx2 => T::DTYPE != DType::U32,
            Isa::Portable => false,
        };
    let voxels = vol.voxels::<T>();
    macro_rules! shade_lanes {
        ($n:literal, $kernel:ident) => {
            |pixels: &[(u32, u32)], colors: &mut [[f32; 4]], cn: &mut Counters| {
                let mut pk = Packet::<$n>::new();
                for (k, &(x, y)) in pixels.iter().enumerate() {
                    if x < w && y < h && space.max_extent > 0.0 {
                        let (o, d) = space.index_ray(&camera.ray_with(&cam_frame, x, y, w, h));
                        pk.set(k, o, d, space.hi);
                    }
                }
                // SAFETY: `isa` is capped to what this CPU runs, and picks the kernel's ISA.
                let samples = unsafe {
                    if preint {
                        kernel::$kernel::<T, true>(voxels, dims, &tables, dt, thr, &mut pk)
                    } else {
                        kernel::$kernel::<T, false>(voxels, dims, &tables, dt, thr, &mut pk)
                    }
                };
                cn.samples += samples;
                cn.level_samples[0] += samples;
                for k in 0..$n {
                    colors[k] = std::array::from_fn(|a| {
                        if a < 3 {
                            pk.c[a][k] + pk.trans[k] * bg[a]
                        } else {
                            pk.trans[k]
                        }
                    });
                }
            }
        };
    }
    let ((img, cn), threads) = with_pool(settings.threads, || match (vector, isa) {
        #[cfg(target_arch = "x86_64")]
        (true, Isa::Avx512) => run_tiles(w, h, 1, 16, 1, 1, &settings.cancel, shade_lanes!(16, raw_lanes_avx512)),
        #[cfg(target_arch = "x86_64")]
        (true, _) => run_tiles(w, h, 1, 8, 1, 1, &settings.cancel, shade_lanes!(8, raw_lanes_avx2)),
        _ => run_tiles(w, h, 1, 1, 1, 1, &settings.cancel, shade),
    })?;
    if cancelled(&settings.cancel) {
        return Err(RenderError::Cancelled);
    }
    let level = LevelStats {
        level: 0,
        bricks: 0,
        bytes: 0,
        samples: cn.samples,
    };
    let stats = finish_stats(
        start,
        0.0,
        (w, h),
        &cn,
        vec![level],
        (0, 0),
        (
            settings.renderer,
            if vector { isa } else { Isa::Portable },
            threads,
            range,
        ),
    );
    Ok((img, stats))
}
