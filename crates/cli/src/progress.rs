//! A terminal progress bar (throughput and ETA) for long commands, silent when stderr is not a
//! terminal. Implements the converter's [`Progress`] and can be advanced by hand.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;
use voxcast_volume::convert::Progress;

/// A byte-counting progress bar on stderr.
pub struct Bar {
    bar: ProgressBar,
}

impl Bar {
    /// A bar labelled `what`, drawn only when stderr is a terminal.
    pub fn new(what: &str) -> Bar {
        let target = if std::io::stderr().is_terminal() {
            ProgressDrawTarget::stderr()
        } else {
            ProgressDrawTarget::hidden()
        };
        let bar = ProgressBar::with_draw_target(Some(0), target);
        let style = ProgressStyle::with_template(
            "{msg} [{bar:30}] {percent:>3}% {binary_bytes}/{binary_total_bytes} {binary_bytes_per_sec} ETA {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
        bar.set_style(style);
        bar.set_message(what.to_string());
        Bar { bar }
    }

    /// Remove the bar from the terminal.
    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}

impl Progress for Bar {
    fn set_total(&self, bytes: u64) {
        self.bar.set_length(bytes);
    }
    fn advance(&self, bytes: u64) {
        self.bar.inc(bytes);
    }
}

/// `1234567` as `1.23 MB` (powers of 1000, as throughput is reported).
pub fn human_bytes(n: u64) -> String {
    let units = ["B", "kB", "MB", "GB", "TB", "PB"];
    let mut v = n as f64;
    let mut u = 0;
    while v >= 1000.0 && u + 1 < units.len() {
        v /= 1000.0;
        u += 1;
    }
    if u == 0 {
        format!("{n} B")
    } else {
        format!("{v:.2} {}", units[u])
    }
}

/// Parse `W,H,D` (or `WxHxD`) into three dimensions.
pub fn parse_dims(s: &str) -> Result<[u64; 3], String> {
    let parts: Vec<&str> = s.split([',', 'x', 'X']).map(str::trim).collect();
    let bad = || format!("'{s}' is not W,H,D (three positive integers)");
    if parts.len() != 3 {
        return Err(bad());
    }
    let mut d = [0u64; 3];
    for (o, p) in d.iter_mut().zip(&parts) {
        *o = p.parse().map_err(|_| bad())?;
    }
    if d.contains(&0) {
        return Err(format!("dimensions '{s}' contain a zero"));
    }
    Ok(d)
}

/// Parse `x,y,z` spacing: three finite positive numbers.
pub fn parse_spacing(s: &str) -> Result<[f64; 3], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let bad = || format!("'{s}' is not a spacing x,y,z (three finite positive numbers)");
    if parts.len() != 3 {
        return Err(bad());
    }
    let mut d = [0f64; 3];
    for (o, p) in d.iter_mut().zip(&parts) {
        *o = p.parse().map_err(|_| bad())?;
        if !o.is_finite() || *o <= 0.0 {
            return Err(bad());
        }
    }
    Ok(d)
}

/// Parse a voxel type name (u8, i8, u16, i16, u32, f32).
pub fn parse_dtype(s: &str) -> Result<voxcast_volume::format::DType, String> {
    s.parse()
        .map_err(|e: voxcast_volume::format::FormatError| e.to_string())
}

/// Parse a byte count with an optional K, M, G or T suffix (powers of 1024; `B`/`iB` allowed).
pub fn parse_size(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let t = t.strip_suffix("iB").or_else(|| t.strip_suffix('B')).unwrap_or(t);
    let (num, mul) = match t.chars().last() {
        Some(c) if c.is_ascii_alphabetic() => {
            let m = match c.to_ascii_uppercase() {
                'K' => 1u64 << 10,
                'M' => 1 << 20,
                'G' => 1 << 30,
                'T' => 1 << 40,
                _ => return Err(format!("unknown size suffix in '{s}' (K, M, G or T)")),
            };
            (&t[..t.len() - 1], m)
        }
        _ => (t, 1),
    };
    num.trim()
        .parse::<u64>()
        .ok()
        .and_then(|n| n.checked_mul(mul))
        .ok_or_else(|| format!("'{s}' is not a byte count"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parsers() {
        assert_eq!(parse_dims("3,4,5"), Ok([3, 4, 5]));
        assert_eq!(parse_dims("3x4x5"), Ok([3, 4, 5]));
        assert!(parse_dims("3,4").is_err());
        assert!(parse_dims("3,0,5").is_err());
        assert_eq!(parse_size("1G"), Ok(1 << 30));
        assert_eq!(parse_size("512MiB"), Ok(512 << 20));
        assert_eq!(parse_size("100"), Ok(100));
        assert!(parse_size("1Q").is_err());
        assert_eq!(parse_size("2g"), Ok(2 << 30));
        assert!(parse_size("99999999999T").is_err());
        assert!(parse_spacing("1,1,nan").is_err());
        assert_eq!(parse_spacing("1,2,0.5"), Ok([1.0, 2.0, 0.5]));
        assert_eq!(human_bytes(1_234_567), "1.23 MB");
    }
}
