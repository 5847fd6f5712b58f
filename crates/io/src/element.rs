//! Element types as files store them, and their conversion to Voxcast's voxel types.
//!
//! Voxcast stores u8, i8, u16, i16, u32 and f32. Inputs may hold more types; the rules are:
//! - the six stored types are copied (byte-swapped when big-endian);
//! - f64 is cast to f32 (values beyond f32's range become +-f32::MAX; documented as lossy);
//! - i32, u64 and i64 are refused with an "unsupported" error, unless a scaling is applied
//!   (then the result is f32);
//! - a scaling `v * slope + inter` (NIfTI scl_*, DICOM Rescale*) is applied in f64 when the user
//!   asks for `--rescale apply` (the default). If slope and intercept are integers and the scaled
//!   range of the stored values fits an integer type, the output is the smallest such type (the
//!   stored type first); otherwise f32. `--rescale keep` stores the raw values.

use voxcast_format::DType;
use voxcast_volume::Endian;

/// An element type as an input file stores it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SrcType {
    /// Unsigned 8-bit.
    U8,
    /// Signed 8-bit.
    I8,
    /// Unsigned 16-bit.
    U16,
    /// Signed 16-bit.
    I16,
    /// Unsigned 32-bit.
    U32,
    /// Signed 32-bit.
    I32,
    /// Unsigned 64-bit.
    U64,
    /// Signed 64-bit.
    I64,
    /// IEEE single.
    F32,
    /// IEEE double.
    F64,
}

impl SrcType {
    /// Bytes per element.
    pub const fn size(self) -> usize {
        match self {
            SrcType::U8 | SrcType::I8 => 1,
            SrcType::U16 | SrcType::I16 => 2,
            SrcType::U32 | SrcType::I32 | SrcType::F32 => 4,
            SrcType::U64 | SrcType::I64 | SrcType::F64 => 8,
        }
    }

    /// A short name for messages.
    pub const fn name(self) -> &'static str {
        match self {
            SrcType::U8 => "uint8",
            SrcType::I8 => "int8",
            SrcType::U16 => "uint16",
            SrcType::I16 => "int16",
            SrcType::U32 => "uint32",
            SrcType::I32 => "int32",
            SrcType::U64 => "uint64",
            SrcType::I64 => "int64",
            SrcType::F32 => "float32",
            SrcType::F64 => "float64",
        }
    }

    /// The Voxcast type holding this type unchanged, if any.
    pub const fn direct(self) -> Option<DType> {
        match self {
            SrcType::U8 => Some(DType::U8),
            SrcType::I8 => Some(DType::I8),
            SrcType::U16 => Some(DType::U16),
            SrcType::I16 => Some(DType::I16),
            SrcType::U32 => Some(DType::U32),
            SrcType::F32 => Some(DType::F32),
            _ => None,
        }
    }

    fn is_float(self) -> bool {
        matches!(self, SrcType::F32 | SrcType::F64)
    }

    /// The full range of an integer type.
    fn range(self) -> (f64, f64) {
        match self {
            SrcType::U8 => (0.0, 255.0),
            SrcType::I8 => (-128.0, 127.0),
            SrcType::U16 => (0.0, 65535.0),
            SrcType::I16 => (-32768.0, 32767.0),
            SrcType::U32 => (0.0, u32::MAX as f64),
            SrcType::I32 => (i32::MIN as f64, i32::MAX as f64),
            SrcType::U64 => (0.0, u64::MAX as f64),
            SrcType::I64 => (i64::MIN as f64, i64::MAX as f64),
            SrcType::F32 | SrcType::F64 => (f64::NEG_INFINITY, f64::INFINITY),
        }
    }

    /// Decode one element at the start of `b` to f64.
    #[inline]
    fn load(self, b: &[u8], endian: Endian) -> f64 {
        macro_rules! rd {
            ($t:ty, $n:expr) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(&b[..$n]);
                match endian {
                    Endian::Little => <$t>::from_le_bytes(a),
                    Endian::Big => <$t>::from_be_bytes(a),
                }
            }};
        }
        match self {
            SrcType::U8 => b[0] as f64,
            SrcType::I8 => b[0] as i8 as f64,
            SrcType::U16 => rd!(u16, 2) as f64,
            SrcType::I16 => rd!(i16, 2) as f64,
            SrcType::U32 => rd!(u32, 4) as f64,
            SrcType::I32 => rd!(i32, 4) as f64,
            SrcType::U64 => rd!(u64, 8) as f64,
            SrcType::I64 => rd!(i64, 8) as f64,
            SrcType::F32 => rd!(f32, 4) as f64,
            SrcType::F64 => rd!(f64, 8),
        }
    }
}

/// Whether to apply a file's value scaling (`--rescale`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RescaleMode {
    /// Store `stored * slope + intercept` (the physical values). The default.
    #[default]
    Apply,
    /// Store the values as the file holds them.
    Keep,
}

/// How to turn a file's elements into voxels of `out`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decode {
    /// The stored element type.
    pub src: SrcType,
    /// The stored byte order.
    pub endian: Endian,
    /// `(slope, intercept)` to apply, if any.
    pub scale: Option<(f64, f64)>,
    /// The voxel type written.
    pub out: DType,
}

/// Why a [`Decode`] cannot be made.
#[derive(Debug, Clone, PartialEq)]
pub struct Unsupported(pub String);

impl Decode {
    /// The decoding of `src` with an optional scaling (ignored unless finite, slope non-zero and
    /// not the identity). `stored_range` narrows the stored values' range (DICOM's BitsStored)
    /// for choosing an integer output type.
    pub fn new(
        src: SrcType,
        endian: Endian,
        scale: Option<(f64, f64)>,
        mode: RescaleMode,
        stored_range: Option<(f64, f64)>,
    ) -> Result<Decode, Unsupported> {
        let scale = match (mode, scale) {
            (RescaleMode::Apply, Some((s, i)))
                if s.is_finite() && i.is_finite() && s != 0.0 && (s, i) != (1.0, 0.0) =>
            {
                Some((s, i))
            }
            _ => None,
        };
        let out = match scale {
            None => match src {
                SrcType::F64 => DType::F32,
                s => s.direct().ok_or_else(|| {
                    Unsupported(format!(
                        "element type {} (Voxcast stores u8, i8, u16, i16, u32 and f32)",
                        s.name()
                    ))
                })?,
            },
            Some((s, i)) => {
                let (lo, hi) = stored_range.unwrap_or_else(|| src.range());
                let (a, b) = (lo * s + i, hi * s + i);
                let (lo, hi) = (a.min(b), a.max(b));
                let integral = s.fract() == 0.0 && i.fract() == 0.0 && !src.is_float();
                let mut candidates = vec![];
                if let Some(d) = src.direct() {
                    candidates.push(d);
                }
                candidates.extend([DType::U8, DType::I8, DType::U16, DType::I16, DType::U32]);
                candidates
                    .into_iter()
                    .find(|d| integral && d.type_range().is_some_and(|(tlo, thi)| lo >= tlo && hi <= thi))
                    .unwrap_or(DType::F32)
            }
        };
        Ok(Decode {
            src,
            endian,
            scale,
            out,
        })
    }

    /// True when the stored bytes are already the output (same type, little-endian, no scaling).
    pub fn is_copy(&self) -> bool {
        self.scale.is_none()
            && self.src.direct() == Some(self.out)
            && (self.endian == Endian::Little || self.src.size() == 1)
    }

    /// Convert `n` elements read from `src` with a stride of `stride` elements into `out`
    /// (`n * out.size()` bytes, little-endian). `src` must hold `(n-1)*stride+1` elements.
    pub fn run(&self, src: &[u8], stride: usize, n: usize, out: &mut [u8]) {
        let es = self.src.size();
        let os = self.out.size();
        debug_assert!(out.len() >= n * os);
        if self.is_copy() && stride == 1 {
            out[..n * os].copy_from_slice(&src[..n * es]);
            return;
        }
        if self.scale.is_none() && self.src.direct() == Some(self.out) {
            // Same type: copy each element, swapping bytes when big-endian.
            for (k, o) in out.chunks_exact_mut(os).take(n).enumerate() {
                let s = &src[k * stride * es..k * stride * es + es];
                o.copy_from_slice(s);
                if self.endian == Endian::Big {
                    o.reverse();
                }
            }
            return;
        }
        let (slope, inter) = self.scale.unwrap_or((1.0, 0.0));
        for (k, o) in out.chunks_exact_mut(os).take(n).enumerate() {
            let v = self.src.load(&src[k * stride * es..], self.endian) * slope + inter;
            store(self.out, v, o);
        }
    }
}

/// Write `v` as a little-endian voxel of `d`: integers rounded to nearest (ties away from zero)
/// and clamped, floats cast with +-Inf and out-of-range values clamped to +-f32::MAX (NaN kept).
fn store(d: DType, v: f64, o: &mut [u8]) {
    match d {
        DType::U8 => o[0] = v.round() as u8,
        DType::I8 => o[0] = v.round() as i8 as u8,
        DType::U16 => o.copy_from_slice(&(v.round() as u16).to_le_bytes()),
        DType::I16 => o.copy_from_slice(&(v.round() as i16).to_le_bytes()),
        DType::U32 => o.copy_from_slice(&(v.round() as u32).to_le_bytes()),
        DType::F32 => {
            let f = if v.is_nan() {
                f32::NAN
            } else {
                v.clamp(-(f32::MAX as f64), f32::MAX as f64) as f32
            };
            o.copy_from_slice(&f.to_le_bytes())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn direct_types_copy_and_swap() {
        let d = Decode::new(SrcType::U16, Endian::Big, None, RescaleMode::Apply, None).unwrap();
        assert_eq!(d.out, DType::U16);
        let mut out = [0u8; 4];
        d.run(&[0x01, 0x02, 0x03, 0x04], 1, 2, &mut out);
        assert_eq!(out, [0x02, 0x01, 0x04, 0x03]);
    }

    #[test]
    fn strided_reads_pick_every_nth() {
        let d = Decode::new(SrcType::U8, Endian::Little, None, RescaleMode::Apply, None).unwrap();
        let mut out = [0u8; 3];
        d.run(&[1, 2, 3, 4, 5, 6, 7], 3, 3, &mut out);
        assert_eq!(out, [1, 4, 7]);
    }

    #[test]
    fn unsupported_types_are_refused_unless_scaled() {
        assert!(Decode::new(SrcType::I32, Endian::Little, None, RescaleMode::Apply, None).is_err());
        let d = Decode::new(SrcType::I32, Endian::Little, Some((0.5, 0.0)), RescaleMode::Apply, None).unwrap();
        assert_eq!(d.out, DType::F32);
        let f = Decode::new(SrcType::F64, Endian::Little, None, RescaleMode::Apply, None).unwrap();
        assert_eq!(f.out, DType::F32);
    }

    #[test]
    fn integer_rescale_picks_a_fitting_integer_type() {
        // CT: 12 stored bits, intercept -1024 gives -1024..3071, which fits i16.
        let d = Decode::new(
            SrcType::U16,
            Endian::Little,
            Some((1.0, -1024.0)),
            RescaleMode::Apply,
            Some((0.0, 4095.0)),
        )
        .unwrap();
        assert_eq!(d.out, DType::I16);
        let mut out = [0u8; 2];
        d.run(&100u16.to_le_bytes(), 1, 1, &mut out);
        assert_eq!(i16::from_le_bytes(out), -924);
        // A fractional slope gives f32.
        let d = Decode::new(SrcType::I16, Endian::Little, Some((0.5, 1.0)), RescaleMode::Apply, None).unwrap();
        assert_eq!(d.out, DType::F32);
        let mut out = [0u8; 4];
        d.run(&(-7i16).to_le_bytes(), 1, 1, &mut out);
        assert_eq!(f32::from_le_bytes(out), -2.5);
    }

    #[test]
    fn keep_and_degenerate_scalings_store_raw_values() {
        for (mode, scale) in [
            (RescaleMode::Keep, Some((2.0, 3.0))),
            (RescaleMode::Apply, Some((0.0, 3.0))),
            (RescaleMode::Apply, Some((f64::NAN, 0.0))),
            (RescaleMode::Apply, Some((1.0, 0.0))),
        ] {
            let d = Decode::new(SrcType::I16, Endian::Little, scale, mode, None).unwrap();
            assert_eq!((d.out, d.scale), (DType::I16, None), "{mode:?} {scale:?}");
        }
    }

    #[test]
    fn f64_beyond_f32_range_clamps() {
        let d = Decode::new(SrcType::F64, Endian::Little, None, RescaleMode::Apply, None).unwrap();
        let mut out = [0u8; 8];
        let mut src = 1e300f64.to_le_bytes().to_vec();
        src.extend_from_slice(&f64::NEG_INFINITY.to_le_bytes());
        d.run(&src, 1, 2, &mut out);
        assert_eq!(f32::from_le_bytes(out[..4].try_into().unwrap()), f32::MAX);
        assert_eq!(f32::from_le_bytes(out[4..].try_into().unwrap()), -f32::MAX);
    }
}
