//! Premultiplied frames: what one part of a sort-last parallel render produces
//! ([`Premultiplied`]), how two parts composite in visibility order ([`over`]), and how a
//! composited frame becomes the same 8-bit image a single process draws
//! ([`Premultiplied::to_image`]).
//!
//! A part is the frame of the rays clipped to one box of the volume: per ray, the colour it
//! accumulated (premultiplied by opacity, no background) and its transmittance. Boxes that
//! partition the volume composite front to back with `over` into the whole ray, exactly as the
//! integrator composites samples, so the background is added once, at the end.

use crate::image::{self, Image};
use crate::packet::Counters;
use crate::settings::{cancelled, Cancel};
use crate::tiles::{run_tiles, shade_tile, PacketBuffers, TILE};

/// One part of a frame at ray resolution (`width x height` rays, supersampling included):
/// per ray `[r, g, b, transmittance]`, colour premultiplied, background not added.
#[derive(Debug, Clone, PartialEq)]
pub struct Premultiplied {
    /// Rays per row.
    pub width: u32,
    /// Rows of rays.
    pub height: u32,
    /// `width * height` rays, row-major, row 0 at the top.
    pub rgbt: Vec<[f32; 4]>,
}

impl Premultiplied {
    /// A part that holds nothing: every ray transparent (colour 0, transmittance 1).
    pub fn transparent(width: u32, height: u32) -> Premultiplied {
        Premultiplied {
            width,
            height,
            rgbt: vec![[0.0, 0.0, 0.0, 1.0]; width as usize * height as usize],
        }
    }

    /// The 8-bit image of a whole composited frame, with `ss x ss` rays per pixel: each pixel is
    /// the mean of its rays' colour over `background`, rounded once (as [`crate::render`] does,
    /// in the same order, so one part gives the same bytes).
    pub fn to_image(&self, ss: u32, background: [f32; 3]) -> Image {
        let ss = ss.max(1);
        let (w, h) = (self.width / ss, self.height / ss);
        let mut img = Image::new(w, h);
        let inv = 1.0 / (ss * ss) as f32;
        for y in 0..h {
            for x in 0..w {
                let mut c = [0f32; 3];
                for sj in 0..ss {
                    for si in 0..ss {
                        let o = self.rgbt[((y * ss + sj) * self.width + x * ss + si) as usize];
                        for a in 0..3 {
                            c[a] += o[a] + o[3] * background[a];
                        }
                    }
                }
                for a in 0..3 {
                    let v = if ss == 1 { c[a] } else { c[a] * inv };
                    img.pixels[((y * w + x) * 3) as usize + a] = image::to_u8(v);
                }
            }
        }
        img
    }
}

/// Composite `back` behind `front`, in place in `front`: the front part's colour plus its
/// transmittance times the back's colour, and the product of the transmittances.
pub fn over(front: &mut [[f32; 4]], back: &[[f32; 4]]) {
    for (f, b) in front.iter_mut().zip(back) {
        let t = f[3];
        *f = [f[0] + t * b[0], f[1] + t * b[1], f[2] + t * b[2], t * b[3]];
    }
}

/// Composite `front` in front of `back`, in place in `back` (the same arithmetic as [`over`]).
pub fn under(back: &mut [[f32; 4]], front: &[[f32; 4]]) {
    for (b, f) in back.iter_mut().zip(front) {
        let t = f[3];
        *b = [f[0] + t * b[0], f[1] + t * b[1], f[2] + t * b[2], t * b[3]];
    }
}

/// What the tiled loop of a frame assembles: the 8-bit image, or a premultiplied part.
pub(crate) trait FrameOutput: Sized + Send {
    /// Run `shade` over every packet of a `w x h` image traced with `ss x ss` rays per pixel
    /// (see [`run_tiles`]).
    #[allow(clippy::too_many_arguments)]
    fn run<F>(
        w: u32,
        h: u32,
        ss: u32,
        pw: u32,
        ph: u32,
        levels: usize,
        cancel: &Option<Cancel>,
        shade: F,
    ) -> (Self, Counters)
    where
        F: Fn(&[(u32, u32)], &mut [[f32; 4]], &mut Counters) + Sync;
}

impl FrameOutput for Image {
    fn run<F>(
        w: u32,
        h: u32,
        ss: u32,
        pw: u32,
        ph: u32,
        levels: usize,
        cancel: &Option<Cancel>,
        shade: F,
    ) -> (Self, Counters)
    where
        F: Fn(&[(u32, u32)], &mut [[f32; 4]], &mut Counters) + Sync,
    {
        run_tiles(w, h, ss, pw, ph, levels, cancel, shade)
    }
}

impl FrameOutput for Premultiplied {
    /// Every ray's `[r, g, b, transmittance]` kept in floats, band by band (one row of tiles)
    /// in parallel.
    fn run<F>(
        w: u32,
        h: u32,
        ss: u32,
        pw: u32,
        ph: u32,
        levels: usize,
        cancel: &Option<Cancel>,
        shade: F,
    ) -> (Self, Counters)
    where
        F: Fn(&[(u32, u32)], &mut [[f32; 4]], &mut Counters) + Sync,
    {
        use rayon::prelude::*;
        let (rw, rh) = (w * ss, h * ss);
        let mut part = Premultiplied::transparent(rw, rh);
        let band_rays = (rw * TILE) as usize;
        let bands: Vec<Counters> = part
            .rgbt
            .par_chunks_mut(band_rays.max(1))
            .enumerate()
            .map(|(ty, band)| {
                let ty = ty as u32;
                let mut cn = Counters::new(levels);
                let mut packet = PacketBuffers::new(pw, ph);
                for tx in 0..rw.div_ceil(TILE) {
                    // A cancelled frame skips the tiles it has not started.
                    if cancelled(cancel) {
                        break;
                    }
                    shade_tile([tx, ty], [rw, rh], [pw, ph], &shade, &mut packet, &mut cn, |x, y, c| {
                        band[((y - ty * TILE) * rw + x) as usize] = c;
                    });
                }
                cn
            })
            .collect();
        let mut total = Counters::new(levels);
        for cn in &bands {
            total.merge(cn);
        }
        (part, total)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn over_and_under_are_the_same_composite() {
        let front = vec![[0.2, 0.1, 0.0, 0.5], [0.0, 0.0, 0.0, 1.0]];
        let back = vec![[0.4, 0.4, 0.4, 0.25], [0.3, 0.2, 0.1, 0.0]];
        let mut a = front.clone();
        over(&mut a, &back);
        let mut b = back.clone();
        under(&mut b, &front);
        assert_eq!(a, b);
        assert_eq!(a[0], [0.4, 0.3, 0.2, 0.125]);
        // A transparent front shows the back unchanged.
        assert_eq!(a[1], back[1]);
    }

    #[test]
    fn to_image_adds_the_background_and_averages_the_rays() {
        let mut p = Premultiplied::transparent(2, 2);
        p.rgbt[0] = [1.0, 0.0, 0.0, 0.0];
        let img = p.to_image(2, [0.0, 0.0, 1.0]);
        assert_eq!((img.width, img.height), (1, 1));
        // Red: 1/4 of the rays; blue: the background through the other three.
        assert_eq!(img.pixels, vec![64, 0, 191]);
    }
}
