//! 8-bit RGB images, PNG input and output, and the quality metrics (PSNR, SSIM).

use crate::error::RenderError;
use std::io::BufWriter;
use std::path::Path;

/// An 8-bit RGB image, rows top to bottom, 3 bytes per pixel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Image {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width * height * 3` bytes.
    pub pixels: Vec<u8>,
}

/// DESIGN.md's output rule: `round(clamp(x, 0, 1) * 255)`, no gamma (NaN becomes 0).
#[inline]
pub fn to_u8(x: f32) -> u8 {
    if x.is_nan() {
        return 0;
    }
    (x.clamp(0.0, 1.0) * 255.0).round() as u8
}

impl Image {
    /// A black image.
    pub fn new(width: u32, height: u32) -> Image {
        Image {
            width,
            height,
            pixels: vec![0; width as usize * height as usize * 3],
        }
    }

    /// The pixel at (x, y).
    pub fn get(&self, x: u32, y: u32) -> [u8; 3] {
        let i = (y as usize * self.width as usize + x as usize) * 3;
        [self.pixels[i], self.pixels[i + 1], self.pixels[i + 2]]
    }

    /// Write as an 8-bit RGB PNG.
    pub fn write_png(&self, path: &Path) -> Result<(), RenderError> {
        let io = |e: std::io::Error| RenderError::Io {
            path: path.to_path_buf(),
            source: e,
        };
        let file = std::fs::File::create(path).map_err(io)?;
        let mut enc = png::Encoder::new(BufWriter::new(file), self.width, self.height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let png_err = |e: png::EncodingError| RenderError::Png(format!("{}: {e}", path.display()));
        let mut w = enc.write_header().map_err(png_err)?;
        w.write_image_data(&self.pixels).map_err(png_err)?;
        w.finish().map_err(png_err)
    }

    /// Read a PNG (8-bit grey, grey+alpha, RGB or RGBA; alpha is dropped) as RGB.
    pub fn read_png(path: &Path) -> Result<Image, RenderError> {
        let file = std::fs::File::open(path).map_err(|e| RenderError::Io {
            path: path.to_path_buf(),
            source: e,
        })?;
        let bad = |why: String| RenderError::Png(format!("{}: {why}", path.display()));
        let mut dec = png::Decoder::new(std::io::BufReader::new(file));
        // Expand palettes and low bit depths to 8 bits; strip 16-bit to 8.
        dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
        // Cap what a small hostile file can make us allocate (8 Gpixel-bytes would be silly).
        dec.set_limits(png::Limits { bytes: 1 << 30 });
        let mut reader = dec.read_info().map_err(|e| bad(e.to_string()))?;
        let mut buf = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).map_err(|e| bad(e.to_string()))?;
        let (w, h) = (info.width, info.height);
        let n = w as usize * h as usize;
        let data = &buf[..info.buffer_size()];
        let pixels: Vec<u8> = match info.color_type {
            png::ColorType::Rgb => data.to_vec(),
            png::ColorType::Rgba => data.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect(),
            png::ColorType::Grayscale => data.iter().flat_map(|&g| [g, g, g]).collect(),
            png::ColorType::GrayscaleAlpha => data.chunks_exact(2).flat_map(|p| [p[0], p[0], p[0]]).collect(),
            png::ColorType::Indexed => return Err(bad("palette image was not expanded".into())),
        };
        if pixels.len() != n * 3 {
            return Err(bad(format!("decoded {} bytes for {w}x{h}", pixels.len())));
        }
        Ok(Image {
            width: w,
            height: h,
            pixels,
        })
    }

    /// A visual difference image: |a - b| per channel, amplified 8 times.
    pub fn diff(&self, other: &Image) -> Result<Image, RenderError> {
        same_size(self, other)?;
        Ok(Image {
            width: self.width,
            height: self.height,
            pixels: self
                .pixels
                .iter()
                .zip(&other.pixels)
                .map(|(&a, &b)| (a.abs_diff(b) as u32 * 8).min(255) as u8)
                .collect(),
        })
    }
}

fn same_size(a: &Image, b: &Image) -> Result<(), RenderError> {
    if a.width != b.width || a.height != b.height {
        return Err(RenderError::Invalid(format!(
            "images differ in size: {}x{} and {}x{}",
            a.width, a.height, b.width, b.height
        )));
    }
    Ok(())
}

/// Mean squared error over all pixels and all three channels.
pub fn mse(a: &Image, b: &Image) -> Result<f64, RenderError> {
    same_size(a, b)?;
    let n = a.pixels.len().max(1) as f64;
    let sum: f64 = a
        .pixels
        .iter()
        .zip(&b.pixels)
        .map(|(&x, &y)| {
            let d = x as f64 - y as f64;
            d * d
        })
        .sum();
    Ok(sum / n)
}

/// PSNR of thesis equation 6.1: `10 log10(255^2 / MSE)` with the MSE over all channels of the
/// 8-bit RGB images; `f64::INFINITY` for identical images.
pub fn psnr(a: &Image, b: &Image) -> Result<f64, RenderError> {
    let m = mse(a, b)?;
    Ok(if m == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (255.0 * 255.0 / m).log10()
    })
}

/// Mean SSIM of the luma (Rec. 601 weights) over 8x8 windows placed every 4 pixels, with the
/// usual constants (K1 = 0.01, K2 = 0.03, L = 255). 1 for identical images. Images smaller than
/// 8 pixels on a side use one window covering the whole image.
pub fn ssim(a: &Image, b: &Image) -> Result<f64, RenderError> {
    same_size(a, b)?;
    let (w, h) = (a.width as usize, a.height as usize);
    let luma = |img: &Image| -> Vec<f64> {
        img.pixels
            .chunks_exact(3)
            .map(|p| 0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64)
            .collect()
    };
    let (la, lb) = (luma(a), luma(b));
    let (c1, c2) = ((0.01f64 * 255.0).powi(2), (0.03f64 * 255.0).powi(2));
    let (wx, wy) = (w.clamp(1, 8), h.clamp(1, 8));
    let mut total = 0.0;
    let mut count = 0usize;
    let mut y = 0;
    while y + wy <= h {
        let mut x = 0;
        while x + wx <= w {
            let (mut sa, mut sb, mut saa, mut sbb, mut sab) = (0.0, 0.0, 0.0, 0.0, 0.0);
            for j in y..y + wy {
                for i in x..x + wx {
                    let (p, q) = (la[j * w + i], lb[j * w + i]);
                    sa += p;
                    sb += q;
                    saa += p * p;
                    sbb += q * q;
                    sab += p * q;
                }
            }
            let n = (wx * wy) as f64;
            let (ma, mb) = (sa / n, sb / n);
            let (va, vb, cov) = (saa / n - ma * ma, sbb / n - mb * mb, sab / n - ma * mb);
            total += ((2.0 * ma * mb + c1) * (2.0 * cov + c2)) / ((ma * ma + mb * mb + c1) * (va + vb + c2));
            count += 1;
            x += 4;
        }
        y += 4;
    }
    Ok(if count == 0 { 1.0 } else { total / count as f64 })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn output_rounding_follows_the_convention() {
        assert_eq!(to_u8(-1.0), 0);
        assert_eq!(to_u8(2.0), 255);
        assert_eq!(to_u8(0.5), 128);
        assert_eq!(to_u8(1.0 / 255.0 * 10.4), 10);
        assert_eq!(to_u8(f32::NAN), 0);
    }

    #[test]
    fn psnr_matches_equation_6_1() {
        let a = Image::new(4, 4);
        let mut b = a.clone();
        assert_eq!(psnr(&a, &b).unwrap(), f64::INFINITY);
        // One channel of one pixel off by 10: MSE = 100 / 48.
        b.pixels[0] = 10;
        let expect = 10.0 * (255.0f64 * 255.0 / (100.0 / 48.0)).log10();
        assert!((psnr(&a, &b).unwrap() - expect).abs() < 1e-12);
        assert!(psnr(&a, &Image::new(4, 5)).is_err());
    }

    #[test]
    fn ssim_is_one_for_identical_and_lower_otherwise() {
        let mut a = Image::new(16, 16);
        for (i, p) in a.pixels.iter_mut().enumerate() {
            *p = (i * 7 % 256) as u8;
        }
        assert!((ssim(&a, &a).unwrap() - 1.0).abs() < 1e-12);
        let mut b = a.clone();
        b.pixels.iter_mut().step_by(5).for_each(|p| *p = 255 - *p);
        assert!(ssim(&a, &b).unwrap() < 0.9);
    }

    #[test]
    fn png_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let mut a = Image::new(5, 3);
        a.pixels.iter_mut().enumerate().for_each(|(i, p)| *p = (i * 17) as u8);
        let path = dir.path().join("a.png");
        a.write_png(&path).unwrap();
        assert_eq!(Image::read_png(&path).unwrap(), a);
        std::fs::write(dir.path().join("bad.png"), b"not a png").unwrap();
        assert!(Image::read_png(&dir.path().join("bad.png")).is_err());
    }
}
