//! The one run-time instruction-set detection every vector kernel in Voxcast goes through.
//!
//! A function compiled with `#[target_feature(enable = ...)]` is undefined behaviour on a CPU
//! (or a VM that masks CPUID bits) lacking any feature it lists, so each [`Isa`] names the exact
//! feature list its entry points enable ([`Isa::features`]) and [`Isa::detect`] checks every one
//! of them. Entry points enable [`AVX512_FEATURES`] or [`AVX2_FEATURES`] (spelled out again in
//! their attributes, which take only literals); a test scans the workspace's sources and fails
//! when an attribute lists a feature outside these lists.

use serde::Serialize;

/// Every feature the AVX-512 entry points enable.
pub const AVX512_FEATURES: &[&str] = &[
    "avx512f", "avx512bw", "avx512vl", "avx512dq", "avx2", "fma", "bmi1", "bmi2",
];

/// Every feature the AVX2 entry points enable.
pub const AVX2_FEATURES: &[&str] = &["avx2", "fma", "bmi1", "bmi2"];

/// The vector instruction set a kernel runs with. Ordered: a larger one runs everything a
/// smaller one does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
pub enum Isa {
    /// Whatever the compile target allows (no run-time features).
    Portable,
    /// AVX2 with FMA, BMI1 and BMI2: 8-wide gathers.
    Avx2,
    /// AVX-512 (F, BW, VL, DQ) with AVX2, FMA, BMI1 and BMI2: 16-wide gathers.
    Avx512,
}

impl Isa {
    /// Every instruction set, narrowest first.
    pub const ALL: [Isa; 3] = [Isa::Portable, Isa::Avx2, Isa::Avx512];

    /// The target features this instruction set's entry points enable.
    pub fn features(self) -> &'static [&'static str] {
        match self {
            Isa::Portable => &[],
            Isa::Avx2 => AVX2_FEATURES,
            Isa::Avx512 => AVX512_FEATURES,
        }
    }

    /// Whether this CPU has every feature of [`Isa::features`].
    pub fn supported(self) -> bool {
        self.features().iter().all(|f| cpu_has(f))
    }

    /// The widest instruction set this CPU supports (every listed feature detected).
    pub fn detect() -> Isa {
        use std::sync::OnceLock;
        static BEST: OnceLock<Isa> = OnceLock::new();
        *BEST.get_or_init(|| {
            Isa::ALL
                .into_iter()
                .rev()
                .find(|i| i.supported())
                .unwrap_or(Isa::Portable)
        })
    }

    /// This instruction set if the CPU runs it, else the best one it does (so a forced setting
    /// can never run instructions the CPU lacks).
    pub fn capped(self) -> Isa {
        self.min(Isa::detect())
    }

    /// The instruction set for the samplers of [`crate::simd`] and the converter's integer loops:
    /// `VOXCAST_SIMD=portable|avx2|avx512` (`scalar` is read as `portable`) if set, capped at what
    /// the CPU supports, else [`Isa::detect`]. Read once per process.
    pub fn from_env() -> Isa {
        use std::sync::OnceLock;
        static LEVEL: OnceLock<Isa> = OnceLock::new();
        *LEVEL.get_or_init(|| {
            match std::env::var("VOXCAST_SIMD").as_deref() {
                Ok("scalar") => Some(Isa::Portable),
                Ok(s) => s.parse().ok(),
                Err(_) => None,
            }
            .map_or_else(Isa::detect, Isa::capped)
        })
    }

    /// Natural lane count for the SIMD renderer on this instruction set.
    pub fn width(self) -> usize {
        match self {
            Isa::Avx512 => 16,
            Isa::Avx2 | Isa::Portable => 8,
        }
    }

    /// Lanes per vector instruction (1 for the portable loop).
    pub fn lanes(self) -> usize {
        match self {
            Isa::Avx512 => 16,
            Isa::Avx2 => 8,
            Isa::Portable => 1,
        }
    }

    /// Name for reports and options.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Avx512 => "avx512",
            Isa::Avx2 => "avx2",
            Isa::Portable => "portable",
        }
    }
}

/// The error of parsing an instruction-set name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("instruction set '{0}' must be 'avx512', 'avx2' or 'portable'")]
pub struct UnknownIsa(pub String);

impl std::str::FromStr for Isa {
    type Err = UnknownIsa;
    fn from_str(s: &str) -> Result<Isa, UnknownIsa> {
        Isa::ALL
            .into_iter()
            .find(|i| i.name() == s)
            .ok_or_else(|| UnknownIsa(s.to_string()))
    }
}

/// Whether the CPU has target feature `f` (one of the lists above; anything else is `false`).
fn cpu_has(f: &str) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        match f {
            "avx512f" => has!("avx512f"),
            "avx512bw" => has!("avx512bw"),
            "avx512vl" => has!("avx512vl"),
            "avx512dq" => has!("avx512dq"),
            "avx2" => has!("avx2"),
            "fma" => has!("fma"),
            "bmi1" => has!("bmi1"),
            "bmi2" => has!("bmi2"),
            _ => false,
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = f;
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::{Path, PathBuf};

    #[test]
    fn every_listed_feature_is_one_the_detection_checks() {
        for f in AVX2_FEATURES {
            assert!(AVX512_FEATURES.contains(f), "AVX-512 must include AVX2's {f}");
        }
        assert_eq!(Isa::Portable.capped(), Isa::Portable);
        assert!(Isa::Avx512.capped() <= Isa::detect());
        assert_eq!("avx2".parse::<Isa>(), Ok(Isa::Avx2));
        assert!("sse9".parse::<Isa>().is_err());
    }

    fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                rust_files(&p, out);
            } else if p.extension().is_some_and(|x| x == "rs") {
                out.push(p);
            }
        }
    }

    /// Issue 19: a function enabling a feature the detection never checks (as `bmi1,bmi2` once
    /// were) is undefined behaviour on a CPU without it. Every `#[target_feature(enable = ...)]`
    /// in the workspace's crates must list a subset of one instruction set's features.
    #[test]
    fn every_target_feature_attribute_is_covered_by_the_detection() {
        let crates = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
        let mut files = Vec::new();
        rust_files(crates, &mut files);
        let needle = ["target_feature(", "enable = \""].concat();
        let mut seen = 0;
        for file in files {
            let text = std::fs::read_to_string(&file).unwrap();
            for (at, _) in text.match_indices(&needle) {
                let rest = &text[at + needle.len()..];
                let list = &rest[..rest.find('"').unwrap()];
                let features: Vec<&str> = list.split(',').map(str::trim).collect();
                let covered = [AVX2_FEATURES, AVX512_FEATURES]
                    .iter()
                    .any(|set| features.iter().all(|f| set.contains(f)));
                assert!(
                    covered,
                    "{}: target_feature \"{list}\" enables features Isa::detect does not check",
                    file.display()
                );
                seen += 1;
            }
        }
        assert!(seen > 0, "no target_feature attribute found: the scan is broken");
    }
}
