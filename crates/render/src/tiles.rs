//! Parallel tiles: the rayon pool of a frame and the tiled image loop both integrators share.

use crate::error::RenderError;
use crate::image::{self, Image};
use crate::packet::Counters;
use crate::settings::{cancelled, Cancel};

/// The rayon pool to run a frame on.
pub(crate) fn with_pool<R: Send>(
    threads: Option<usize>,
    f: impl FnOnce() -> R + Send,
) -> Result<(R, usize), RenderError> {
    match threads {
        None => Ok((f(), rayon::current_num_threads())),
        Some(n) => {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .map_err(|e| RenderError::Invalid(format!("cannot start {n} threads: {e}")))?;
            Ok((pool.install(f), n))
        }
    }
}

/// Tile edge in pixels (a multiple of every packet's width and height).
pub(crate) const TILE: u32 = 32;

/// The per-packet buffers a tile walk reuses: the packet's ray coordinates and their colours.
pub(crate) struct PacketBuffers {
    pixels: Vec<(u32, u32)>,
    colors: Vec<[f32; 4]>,
}

impl PacketBuffers {
    pub(crate) fn new(pw: u32, ph: u32) -> PacketBuffers {
        PacketBuffers {
            pixels: Vec::with_capacity((pw * ph) as usize),
            colors: vec![[0f32; 4]; (pw * ph) as usize],
        }
    }
}

/// Run `shade` on every packet of `pw x ph` rays of tile `t` of a `r[0] x r[1]` ray image (`p`
/// the packet's size), and hand each ray inside the image with its `[r, g, b, transmittance]`
/// to `store`.
pub(crate) fn shade_tile<F>(
    t: [u32; 2],
    r: [u32; 2],
    p: [u32; 2],
    shade: &F,
    b: &mut PacketBuffers,
    cn: &mut Counters,
    mut store: impl FnMut(u32, u32, [f32; 4]),
) where
    F: Fn(&[(u32, u32)], &mut [[f32; 4]], &mut Counters),
{
    let ([tx, ty], [rw, rh], [pw, ph]) = (t, r, p);
    for py in (0..TILE).step_by(ph as usize) {
        for px in (0..TILE).step_by(pw as usize) {
            b.pixels.clear();
            for j in 0..ph {
                for i in 0..pw {
                    b.pixels.push((tx * TILE + px + i, ty * TILE + py + j));
                }
            }
            if b.pixels[0].0 >= rw || b.pixels[0].1 >= rh {
                continue;
            }
            shade(&b.pixels, &mut b.colors, cn);
            for (k, &(x, y)) in b.pixels.iter().enumerate() {
                if x < rw && y < rh {
                    store(x, y, b.colors[k]);
                }
            }
        }
    }
}

/// Run `shade` on every packet of `pw x ph` rays of every tile, in parallel over tiles, and
/// assemble the `w x h` image. Rays are traced at `ss` times the image's resolution per axis
/// (`ss` divides [`TILE`]); each pixel is the mean of its `ss x ss` rays in linear colour, rounded
/// to 8 bits once. A tile keeps only its 8-bit pixels until its band (one row of tiles) is
/// copied into the image. `shade` fills lane colours over the background and, fourth, the
/// lanes' transmittance (row-major within the packet) for ray-image coordinates.
#[allow(clippy::too_many_arguments)]
pub(crate) fn run_tiles<F>(
    w: u32,
    h: u32,
    ss: u32,
    pw: u32,
    ph: u32,
    levels: usize,
    cancel: &Option<Cancel>,
    shade: F,
) -> (Image, Counters)
where
    F: Fn(&[(u32, u32)], &mut [[f32; 4]], &mut Counters) + Sync,
{
    use rayon::prelude::*;
    let (rw, rh) = (w * ss, h * ss);
    let tiles_x = rw.div_ceil(TILE);
    // Output pixels per tile edge.
    let ob = TILE / ss;
    let tile = |tx: u32, ty: u32| -> (Vec<u8>, Counters) {
        let mut cn = Counters::new(levels);
        let mut out = vec![[0f32; 3]; (TILE * TILE) as usize];
        // A cancelled frame skips the tiles it has not started.
        if cancelled(cancel) {
            return (Vec::new(), cn);
        }
        let mut packet = PacketBuffers::new(pw, ph);
        shade_tile([tx, ty], [rw, rh], [pw, ph], &shade, &mut packet, &mut cn, |x, y, c| {
            out[((y - ty * TILE) * TILE + (x - tx * TILE)) as usize] = [c[0], c[1], c[2]];
        });
        // Box-filter each pixel's rays, then round once.
        let inv = 1.0 / (ss * ss) as f32;
        let mut px8 = vec![0u8; (ob * ob * 3) as usize];
        for j in 0..ob {
            for i in 0..ob {
                let mut c = [0f32; 3];
                for sj in 0..ss {
                    for si in 0..ss {
                        let o = out[((j * ss + sj) * TILE + i * ss + si) as usize];
                        for a in 0..3 {
                            c[a] += o[a];
                        }
                    }
                }
                for a in 0..3 {
                    let v = if ss == 1 { c[a] } else { c[a] * inv };
                    px8[((j * ob + i) * 3) as usize + a] = image::to_u8(v);
                }
            }
        }
        (px8, cn)
    };
    // The image is written band by band (one row of tiles): only the bands being traced hold
    // their tiles' pixels, not the whole frame twice.
    let mut img = Image::new(w, h);
    let band_bytes = (w * ob * 3) as usize;
    let bands: Vec<Counters> = img
        .pixels
        .par_chunks_mut(band_bytes.max(1))
        .enumerate()
        .map(|(ty, band)| {
            let ty = ty as u32;
            let tiles: Vec<(Vec<u8>, Counters)> = (0..tiles_x).into_par_iter().map(|tx| tile(tx, ty)).collect();
            let mut total = Counters::new(levels);
            for (tx, (px8, cn)) in (0..tiles_x).zip(tiles) {
                total.merge(&cn);
                if px8.is_empty() {
                    continue;
                }
                for j in 0..ob {
                    for i in 0..ob {
                        let (x, y) = (tx * ob + i, ty * ob + j);
                        if x < w && y < h {
                            let p = ((j * w + x) * 3) as usize;
                            let q = ((j * ob + i) * 3) as usize;
                            band[p..p + 3].copy_from_slice(&px8[q..q + 3]);
                        }
                    }
                }
            }
            total
        })
        .collect();
    let mut total = Counters::new(levels);
    for cn in &bands {
        total.merge(cn);
    }
    (img, total)
}
