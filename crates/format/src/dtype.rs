use crate::FormatError;
use std::fmt;
use std::str::FromStr;

/// The type of one voxel. Stored little-endian in bricks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DType {
    U8,
    I8,
    U16,
    I16,
    U32,
    F32,
}

impl DType {
    /// Every voxel type, in code order.
    pub const ALL: [DType; 6] = [DType::U8, DType::I8, DType::U16, DType::I16, DType::U32, DType::F32];

    /// Bytes per voxel.
    pub const fn size(self) -> usize {
        match self {
            DType::U8 | DType::I8 => 1,
            DType::U16 | DType::I16 => 2,
            DType::U32 | DType::F32 => 4,
        }
    }

    /// The code stored in the header (see docs/format.md).
    pub const fn code(self) -> u8 {
        match self {
            DType::U8 => 0,
            DType::U16 => 1,
            DType::I16 => 2,
            DType::F32 => 3,
            DType::U32 => 4,
            DType::I8 => 5,
        }
    }

    pub fn from_code(code: u8) -> Result<DType, FormatError> {
        DType::ALL
            .into_iter()
            .find(|d| d.code() == code)
            .ok_or(FormatError::BadDType(code))
    }

    pub const fn name(self) -> &'static str {
        match self {
            DType::U8 => "u8",
            DType::I8 => "i8",
            DType::U16 => "u16",
            DType::I16 => "i16",
            DType::U32 => "u32",
            DType::F32 => "f32",
        }
    }

    pub const fn is_float(self) -> bool {
        matches!(self, DType::F32)
    }

    /// The full range of an integer type; `None` for floats (their default range is the data's).
    pub const fn type_range(self) -> Option<(f64, f64)> {
        match self {
            DType::U8 => Some((0.0, 255.0)),
            DType::I8 => Some((-128.0, 127.0)),
            DType::U16 => Some((0.0, 65535.0)),
            DType::I16 => Some((-32768.0, 32767.0)),
            DType::U32 => Some((0.0, 4294967295.0)),
            DType::F32 => None,
        }
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for DType {
    type Err = FormatError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let lower = s.to_ascii_lowercase();
        let d = match lower.as_str() {
            "u8" | "uint8" => DType::U8,
            "i8" | "int8" => DType::I8,
            "u16" | "uint16" => DType::U16,
            "i16" | "int16" => DType::I16,
            "u32" | "uint32" => DType::U32,
            "f32" | "float32" | "float" => DType::F32,
            _ => return Err(FormatError::UnknownDType(s.to_string())),
        };
        Ok(d)
    }
}

mod sealed {
    /// Only this crate implements [`super::Voxel`]: the vector gathers read `DTYPE.size()` bytes
    /// per voxel and trust it to be the type's size, so an outside type could make them read
    /// out of bounds.
    pub trait Sealed {}
    impl Sealed for u8 {}
    impl Sealed for i8 {}
    impl Sealed for u16 {}
    impl Sealed for i16 {}
    impl Sealed for u32 {}
    impl Sealed for f32 {}
}

/// A voxel value type: the bridge between stored bytes and the `f32` the samplers compute in.
/// Sealed: implemented for exactly the [`DType`]s (u8, i8, u16, i16, u32, f32), each with
/// `DTYPE.size() == size_of::<Self>()`.
pub trait Voxel: sealed::Sealed + bytemuck::Pod + Send + Sync + PartialEq + Default + fmt::Debug + 'static {
    const DTYPE: DType;
    fn to_f32(self) -> f32;
    fn to_f64(self) -> f64;
    /// Round to nearest (ties away from zero) and clamp to the type's range; floats just cast.
    fn from_f64(v: f64) -> Self;
    /// Decode from `DTYPE.size()` little-endian bytes.
    fn from_le_slice(b: &[u8]) -> Self;
    /// Encode as little-endian bytes into `out` (length `DTYPE.size()`).
    fn write_le(self, out: &mut [u8]);
    /// The raw bit pattern, widened; two voxels are identical when these are equal.
    fn bits(self) -> u32;
}

macro_rules! int_voxel {
    ($t:ty, $d:expr, $n:expr) => {
        impl Voxel for $t {
            const DTYPE: DType = $d;
            #[inline(always)]
            fn to_f32(self) -> f32 {
                self as f32
            }
            #[inline(always)]
            fn to_f64(self) -> f64 {
                self as f64
            }
            #[inline(always)]
            fn from_f64(v: f64) -> Self {
                // `as` saturates and maps NaN to 0, which is what we want for integers.
                v.round() as $t
            }
            #[inline(always)]
            fn from_le_slice(b: &[u8]) -> Self {
                let mut a = [0u8; $n];
                a.copy_from_slice(&b[..$n]);
                <$t>::from_le_bytes(a)
            }
            #[inline(always)]
            fn write_le(self, out: &mut [u8]) {
                out[..$n].copy_from_slice(&self.to_le_bytes());
            }
            #[inline(always)]
            fn bits(self) -> u32 {
                self as u32
            }
        }
    };
}

int_voxel!(u8, DType::U8, 1);
int_voxel!(i8, DType::I8, 1);
int_voxel!(u16, DType::U16, 2);
int_voxel!(i16, DType::I16, 2);
int_voxel!(u32, DType::U32, 4);

impl Voxel for f32 {
    const DTYPE: DType = DType::F32;
    #[inline(always)]
    fn to_f32(self) -> f32 {
        self
    }
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self as f64
    }
    #[inline(always)]
    fn from_f64(v: f64) -> Self {
        v as f32
    }
    #[inline(always)]
    fn from_le_slice(b: &[u8]) -> Self {
        f32::from_le_bytes([b[0], b[1], b[2], b[3]])
    }
    #[inline(always)]
    fn write_le(self, out: &mut [u8]) {
        out[..4].copy_from_slice(&self.to_le_bytes());
    }
    #[inline(always)]
    fn bits(self) -> u32 {
        self.to_bits()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_round_trip() {
        for d in DType::ALL {
            assert_eq!(DType::from_code(d.code()).unwrap(), d);
            assert_eq!(d.name().parse::<DType>().unwrap(), d);
        }
        assert!(DType::from_code(99).is_err());
        assert!("u64".parse::<DType>().is_err());
    }

    #[test]
    fn every_voxel_type_is_as_large_as_its_dtype_says() {
        fn size<T: Voxel>() {
            assert_eq!(T::DTYPE.size(), std::mem::size_of::<T>(), "{:?}", T::DTYPE);
        }
        size::<u8>();
        size::<i8>();
        size::<u16>();
        size::<i16>();
        size::<u32>();
        size::<f32>();
    }

    #[test]
    fn integer_rounding_clamps() {
        assert_eq!(u8::from_f64(255.6), 255);
        assert_eq!(u8::from_f64(-3.0), 0);
        assert_eq!(u16::from_f64(2.5), 3);
        assert_eq!(i16::from_f64(-2.5), -3);
        assert_eq!(u16::from_f64(f64::NAN), 0);
    }
}
