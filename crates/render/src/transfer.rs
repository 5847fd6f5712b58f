//! Transfer functions: piecewise-linear colour and extinction over a normalized key in `[0, 1]`,
//! read from the thesis's text format, ParaView's colour-map JSON, or a built-in preset; and the
//! lookup tables the integrators use (point-sampled, pre-integrated, and the maximum-extinction
//! query behind empty-space skipping).

use crate::error::RenderError;
use serde_json::Value;
use std::path::Path;

/// A piecewise-linear transfer function (DESIGN.md section 2, "Value mapping" and "Optical model").
///
/// Keys are normalized: key 0 maps to the low end of the value range, key 1 to the high end.
/// Outside its first and last key each curve is constant. `sigma` is an extinction coefficient per
/// unit of world length (the volume's longest edge is 1).
#[derive(Debug, Clone, PartialEq)]
pub struct TransferFunction {
    /// `(key, [r, g, b])`, sorted by key, colours in `[0, 1]`.
    pub colors: Vec<(f64, [f64; 3])>,
    /// `(key, sigma)`, sorted by key, sigma >= 0.
    pub sigma: Vec<(f64, f64)>,
    /// The value range the keys were normalized from, when the file gave keys in data units
    /// (ParaView). It is the default value range for this TF; `--range` still overrides it.
    pub native_range: Option<[f64; 2]>,
}

/// One colour point: key and RGB.
type ColorPoint = (f64, [f64; 3]);

/// Names of the built-in presets, for `--tf NAME`.
pub const PRESETS: [&str; 5] = ["gray", "bone", "hot", "cool-warm", "em"];

/// Opacity of a ParaView `Points` entry is taken to be reached over this fraction of the
/// volume's longest edge: `sigma = -ln(1 - a) * PARAVIEW_SIGMA_SCALE` (one voxel of a 256^3 volume).
pub const PARAVIEW_SIGMA_SCALE: f64 = 256.0;

fn piecewise<const K: usize>(points: &[(f64, [f64; K])], k: f64) -> [f64; K] {
    let first = points[0];
    if k <= first.0 || points.len() == 1 {
        return first.1;
    }
    for w in points.windows(2) {
        let (a, b) = (w[0], w[1]);
        if k <= b.0 {
            let span = b.0 - a.0;
            let t = if span > 0.0 { (k - a.0) / span } else { 1.0 };
            return std::array::from_fn(|i| a.1[i] + (b.1[i] - a.1[i]) * t);
        }
    }
    points[points.len() - 1].1
}

impl TransferFunction {
    /// Build from points (sorted here), validating every number.
    pub fn new(
        mut colors: Vec<(f64, [f64; 3])>,
        mut sigma: Vec<(f64, f64)>,
        native_range: Option<[f64; 2]>,
    ) -> Result<TransferFunction, RenderError> {
        let bad = |why: String| RenderError::TransferFunction(why);
        if colors.is_empty() || sigma.is_empty() {
            return Err(bad(
                "a transfer function needs at least one colour and one opacity point".into(),
            ));
        }
        for (k, c) in &colors {
            if !k.is_finite() || c.iter().any(|v| !v.is_finite() || *v < 0.0 || *v > 1.0) {
                return Err(bad(format!(
                    "colour point {k} {c:?}: key must be finite, colours in [0,1]"
                )));
            }
        }
        for (k, s) in &sigma {
            if !k.is_finite() || !s.is_finite() || *s < 0.0 {
                return Err(bad(format!("opacity point {k} {s}: key must be finite, opacity >= 0")));
            }
        }
        colors.sort_by(|a, b| a.0.total_cmp(&b.0));
        sigma.sort_by(|a, b| a.0.total_cmp(&b.0));
        Ok(TransferFunction {
            colors,
            sigma,
            native_range,
        })
    }

    /// Colour at normalized key `k`.
    pub fn color(&self, k: f64) -> [f64; 3] {
        piecewise(&self.colors, k)
    }

    /// Extinction at normalized key `k`.
    pub fn sigma_at(&self, k: f64) -> f64 {
        piecewise_scalar(&self.sigma, k)
    }

    /// Maximum extinction over keys `[a, b]` (exact: the curve is piecewise linear, so the
    /// maximum is at an end or at a key inside).
    pub fn max_sigma(&self, a: f64, b: f64) -> f64 {
        let mut m = self.sigma_at(a).max(self.sigma_at(b));
        for &(k, s) in &self.sigma {
            if k > a && k < b {
                m = m.max(s);
            }
        }
        m
    }

    /// The thesis's text format (section 5.2): `n`, n lines `key r g b`, `m`, m lines
    /// `key alpha`; whitespace separated, keys in `[0, 1]`.
    pub fn parse_text(text: &str) -> Result<TransferFunction, RenderError> {
        let mut tokens = text.split_whitespace();
        let bad = |why: String| RenderError::TransferFunction(why);
        let mut num = |what: &str| -> Result<f64, RenderError> {
            let t = tokens
                .next()
                .ok_or_else(|| bad(format!("file ends where {what} was expected")))?;
            t.parse::<f64>()
                .map_err(|_| bad(format!("'{t}' is not a number ({what})")))
        };
        let count = |v: f64, what: &str| -> Result<usize, RenderError> {
            if v.fract() != 0.0 || !(1.0..=1e6).contains(&v) {
                return Err(bad(format!(
                    "{what} count {v} must be a whole number from 1 to 1000000"
                )));
            }
            Ok(v as usize)
        };
        let n = count(num("the number of colours")?, "colour")?;
        let mut colors = Vec::new();
        for _ in 0..n {
            let k = num("a colour key")?;
            colors.push((k, [num("red")?, num("green")?, num("blue")?]));
        }
        let m = count(num("the number of opacity values")?, "opacity")?;
        let mut sigma = Vec::new();
        for _ in 0..m {
            sigma.push((num("an opacity key")?, num("an opacity value")?));
        }
        if tokens.next().is_some() {
            return Err(bad("unexpected text after the last opacity value".into()));
        }
        if colors
            .iter()
            .map(|c| c.0)
            .chain(sigma.iter().map(|s| s.0))
            .any(|k| !(0.0..=1.0).contains(&k))
        {
            return Err(bad("keys must lie in [0,1]".into()));
        }
        TransferFunction::new(colors, sigma, None)
    }

    /// ParaView's colour-map JSON (an array of presets or one object): `RGBPoints` is
    /// `[x, r, g, b, ...]` and `Points` is `[x, alpha, midpoint, sharpness, ...]` with x in data
    /// units. The first preset is used. Midpoint and sharpness are ignored (linear segments);
    /// alpha becomes sigma by [`PARAVIEW_SIGMA_SCALE`]; without `Points` opacity ramps 0 -> 1.
    pub fn parse_paraview(text: &str) -> Result<TransferFunction, RenderError> {
        let bad = |why: String| RenderError::TransferFunction(why);
        let v: Value = serde_json::from_str(text).map_err(|e| bad(format!("not valid JSON: {e}")))?;
        let obj = match &v {
            Value::Array(a) => a.first().ok_or_else(|| bad("empty preset array".into()))?,
            o => o,
        };
        let numbers = |key: &str, stride: usize| -> Result<Option<Vec<f64>>, RenderError> {
            let Some(a) = obj.get(key) else { return Ok(None) };
            let a = a.as_array().ok_or_else(|| bad(format!("{key} is not an array")))?;
            let out: Option<Vec<f64>> = a.iter().map(|x| x.as_f64()).collect();
            let out = out.ok_or_else(|| bad(format!("{key} holds something that is not a number")))?;
            if out.is_empty() || out.len() % stride != 0 {
                return Err(bad(format!("{key} must hold groups of {stride} numbers")));
            }
            Ok(Some(out))
        };
        let rgb = numbers("RGBPoints", 4)?.ok_or_else(|| bad("no RGBPoints".into()))?;
        let pts = numbers("Points", 4)?;
        let mut keys: Vec<f64> = rgb.chunks(4).map(|c| c[0]).collect();
        if let Some(p) = &pts {
            keys.extend(p.chunks(4).map(|c| c[0]));
        }
        let lo = keys.iter().cloned().fold(f64::INFINITY, f64::min);
        let hi = keys.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        if !lo.is_finite() || !hi.is_finite() {
            return Err(bad("keys must be finite".into()));
        }
        let span = if hi > lo { hi - lo } else { 1.0 };
        let norm = |x: f64| (x - lo) / span;
        let colors = rgb.chunks(4).map(|c| (norm(c[0]), [c[1], c[2], c[3]])).collect();
        let to_sigma = |a: f64| -(1.0 - a.clamp(0.0, 0.999_999)).ln() * PARAVIEW_SIGMA_SCALE;
        let sigma = match &pts {
            Some(p) => {
                if p.chunks(4).any(|c| !(0.0..=1.0).contains(&c[1])) {
                    return Err(bad("Points opacities must lie in [0,1]".into()));
                }
                p.chunks(4).map(|c| (norm(c[0]), to_sigma(c[1]))).collect()
            }
            None => vec![(0.0, 0.0), (1.0, to_sigma(0.5))],
        };
        TransferFunction::new(colors, sigma, Some([lo, lo + span]))
    }

    /// A built-in preset by name (see [`PRESETS`]).
    pub fn preset(name: &str) -> Option<TransferFunction> {
        let (colors, sigma): (Vec<ColorPoint>, Vec<(f64, f64)>) = match name {
            "gray" => (
                vec![(0.0, [0.0; 3]), (1.0, [1.0; 3])],
                vec![(0.0, 0.0), (0.1, 0.0), (1.0, 40.0)],
            ),
            "bone" => (
                vec![
                    (0.0, [0.0, 0.0, 0.0]),
                    (0.25, [0.75, 0.45, 0.35]),
                    (0.45, [0.9, 0.7, 0.55]),
                    (0.7, [1.0, 1.0, 0.92]),
                    (1.0, [1.0, 1.0, 1.0]),
                ],
                vec![
                    (0.0, 0.0),
                    (0.18, 0.0),
                    (0.28, 4.0),
                    (0.4, 2.0),
                    (0.55, 60.0),
                    (1.0, 120.0),
                ],
            ),
            "hot" => (
                vec![
                    (0.0, [0.0, 0.0, 0.0]),
                    (0.35, [0.9, 0.1, 0.0]),
                    (0.7, [1.0, 0.85, 0.1]),
                    (1.0, [1.0, 1.0, 1.0]),
                ],
                vec![(0.0, 0.0), (0.15, 0.0), (1.0, 60.0)],
            ),
            "cool-warm" => (
                vec![
                    (0.0, [0.23, 0.30, 0.75]),
                    (0.5, [0.87, 0.87, 0.87]),
                    (1.0, [0.71, 0.02, 0.15]),
                ],
                vec![(0.0, 0.0), (0.2, 0.0), (0.5, 8.0), (1.0, 40.0)],
            ),
            "em" => (
                vec![(0.0, [1.0, 1.0, 1.0]), (0.5, [0.6, 0.6, 0.65]), (1.0, [0.1, 0.1, 0.15])],
                vec![(0.0, 30.0), (0.4, 4.0), (0.6, 0.0), (1.0, 0.0)],
            ),
            _ => return None,
        };
        TransferFunction::new(colors, sigma, None).ok()
    }

    /// Load `spec`: a preset name, or a file (`.json` as ParaView, anything else as the
    /// thesis's text format).
    pub fn load(spec: &str) -> Result<TransferFunction, RenderError> {
        if let Some(tf) = TransferFunction::preset(spec) {
            return Ok(tf);
        }
        let path = Path::new(spec);
        if !path.exists() {
            return Err(RenderError::TransferFunction(format!(
                "'{spec}' is neither a preset ({}) nor an existing file",
                PRESETS.join(", ")
            )));
        }
        let text = std::fs::read_to_string(path).map_err(|e| RenderError::Io {
            path: path.to_path_buf(),
            source: e,
        })?;
        let json = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("json"))
            || text.trim_start().starts_with(['[', '{']);
        if json {
            TransferFunction::parse_paraview(&text)
        } else {
            TransferFunction::parse_text(&text)
        }
    }
}

fn piecewise_scalar(points: &[(f64, f64)], k: f64) -> f64 {
    let first = points[0];
    if k <= first.0 || points.len() == 1 {
        return first.1;
    }
    for w in points.windows(2) {
        let (a, b) = (w[0], w[1]);
        if k <= b.0 {
            let span = b.0 - a.0;
            let t = if span > 0.0 { (k - a.0) / span } else { 1.0 };
            return a.1 + (b.1 - a.1) * t;
        }
    }
    points[points.len() - 1].1
}

/// Resolution of the point-sampled table (entries over the value range, linear in between).
pub const POINT_TABLE_SIZE: usize = 4096;
/// Resolution per axis of the pre-integration table.
pub const PREINT_TABLE_SIZE: usize = 256;

/// Range-maximum over bins in O(1) per query after an O(n log n) precomputation (sparse table).
#[derive(Debug, Clone)]
pub struct MaxQuery {
    rows: Vec<Vec<f32>>,
}

impl MaxQuery {
    fn new(bins: Vec<f32>) -> MaxQuery {
        let mut rows = vec![bins];
        let mut w = 1;
        while 2 * w <= rows[0].len() {
            let prev = rows.last().unwrap();
            let next: Vec<f32> = (0..prev.len() - w).map(|i| prev[i].max(prev[i + w])).collect();
            rows.push(next);
            w *= 2;
        }
        MaxQuery { rows }
    }

    /// Maximum over bins `a..=b` (`a <= b`, both in range).
    #[inline]
    fn query(&self, a: usize, b: usize) -> f32 {
        let len = b - a + 1;
        let r = (usize::BITS - 1 - len.leading_zeros()) as usize;
        self.rows[r][a].max(self.rows[r][b + 1 - (1 << r)])
    }
}

/// The tables one frame renders with: the TF resolved over a value range `[lo, hi]`.
///
/// * Point-sampled: [`POINT_TABLE_SIZE`] entries `[sigma, r, g, b]` at evenly spaced values
///   from `lo` to `hi`, interpolated linearly.
/// * Pre-integrated: a [`PREINT_TABLE_SIZE`]^2 table. Entry (i, j) holds, for the value interval
///   from grid value i (front) to grid value j (back), the TF's mean extinction over the interval
///   and the extinction-weighted mean colour. It is built from prefix integrals of sigma, sigma*c
///   and c over the grid, each integrated exactly (Simpson's rule on every piece between keys,
///   where sigma*c is quadratic), so building costs O(n^2) and no numerical quadrature error.
///   Lookups are bilinear in (front, back).
/// * Both tables are stored compactly for the vector kernels' gathers: each entry is 64 bits,
///   extinction as `f32` and colour with 10 bits per channel (error at most 1/2046, an eighth
///   of an 8-bit output step), so one 64-bit gather reads a whole entry. The pre-integration
///   table is 512 KiB, so it stays in L2.
/// * Empty-space skipping: the exact maximum of sigma on each grid bin, with a sparse table, so
///   "is the TF zero on `[min, max]`" is O(1) per node. The query covers every table entry a
///   lookup for a value in `[min, max]` can touch, so skipping never changes the picture.
#[derive(Debug, Clone)]
pub struct TfTables {
    /// Low end of the value range (key 0).
    pub lo: f64,
    /// High end of the value range (key 1).
    pub hi: f64,
    /// Point-sampled entries ([`entry`]: extinction and packed colour), [`POINT_TABLE_SIZE`] of them.
    pub(crate) point: Vec<u64>,
    /// Pre-integrated entries ([`entry`]: mean extinction and extinction-weighted mean colour),
    /// row-major (front value, back value), [`PREINT_TABLE_SIZE`]^2 of them.
    pub(crate) preint: Vec<u64>,
    pub(crate) point_scale: f32,
    pub(crate) preint_scale: f32,
    pub(crate) offset: f32,
    pub(crate) preintegrated: bool,
    max_query: MaxQuery,
    /// Per bin, how fast the TF changes (see [`TfTables::change_rate`]).
    slope_query: MaxQuery,
    max_scale: f64,
    max_bins: usize,
    /// A label volume's tables ([`TfTables::labels`]): samples take the nearest voxel.
    pub(crate) nearest: bool,
}

impl TfTables {
    /// Resolve `tf` over values `[lo, hi]` (`hi <= lo` is treated as `hi = lo + 1`).
    pub fn new(tf: &TransferFunction, lo: f64, hi: f64, preintegrated: bool) -> TfTables {
        let hi = if hi > lo { hi } else { lo + 1.0 };
        let key_of = |i: usize, n: usize| i as f64 / (n - 1) as f64;
        let point: Vec<u64> = (0..POINT_TABLE_SIZE)
            .map(|i| {
                let k = key_of(i, POINT_TABLE_SIZE);
                entry(tf.sigma_at(k), tf.color(k))
            })
            .collect();
        let n = PREINT_TABLE_SIZE;
        let preint: Vec<u64> = if preintegrated {
            build_preint(tf, n)
                .iter()
                .map(|e| entry(e[0], [e[1], e[2], e[3]]))
                .collect()
        } else {
            Vec::new()
        };
        let bins = if preintegrated { n } else { POINT_TABLE_SIZE };
        let max_bins: Vec<f32> = (0..bins - 1)
            .map(|b| tf.max_sigma(key_of(b, bins), key_of(b + 1, bins)) as f32)
            .collect();
        // How fast the TF changes per unit of key on each bin: the extinction's slope plus the
        // extinction times the colour's slope (the change of emitted colour per unit length),
        // from 16 sub-steps per bin (exact for pieces longer than a sub-step).
        let slope_bins: Vec<f32> = (0..bins - 1)
            .map(|b| {
                let (k0, k1) = (key_of(b, bins), key_of(b + 1, bins));
                let sub = 16;
                let dk = (k1 - k0) / sub as f64;
                let mut m = 0f64;
                for j in 0..sub {
                    let (a, z) = (k0 + j as f64 * dk, k0 + (j + 1) as f64 * dk);
                    let (sa, sz) = (tf.sigma_at(a), tf.sigma_at(z));
                    let (ca, cz) = (tf.color(a), tf.color(z));
                    let dc = (0..3).map(|i| (ca[i] - cz[i]).abs()).fold(0.0, f64::max);
                    m = m.max(((sa - sz).abs() + sa.max(sz) * dc) / dk);
                }
                m as f32
            })
            .collect();
        let span = hi - lo;
        TfTables {
            lo,
            hi,
            point,
            preint,
            point_scale: ((POINT_TABLE_SIZE - 1) as f64 / span) as f32,
            preint_scale: ((n - 1) as f64 / span) as f32,
            offset: lo as f32,
            preintegrated,
            max_query: MaxQuery::new(max_bins),
            slope_query: MaxQuery::new(slope_bins),
            max_scale: (bins - 1) as f64 / span,
            max_bins: bins - 1,
            nearest: false,
        }
    }

    /// Point-sampled tables from their parts: `point` ([`POINT_TABLE_SIZE`] entries over
    /// `[lo, hi]`) and the per-bin extinction maxima for skipping (one fewer); no
    /// pre-integration, and a change rate of 0 (the caller measures error its own way).
    pub(crate) fn from_parts(lo: f64, hi: f64, point: Vec<u64>, max_bins: Vec<f32>, nearest: bool) -> TfTables {
        assert!(point.len() == POINT_TABLE_SIZE && max_bins.len() == POINT_TABLE_SIZE - 1);
        let span = hi - lo;
        let bins = max_bins.len();
        TfTables {
            lo,
            hi,
            point,
            preint: Vec::new(),
            point_scale: ((POINT_TABLE_SIZE - 1) as f64 / span) as f32,
            preint_scale: 0.0,
            offset: lo as f32,
            preintegrated: false,
            max_query: MaxQuery::new(max_bins),
            slope_query: MaxQuery::new(vec![0.0; bins]),
            max_scale: bins as f64 / span,
            max_bins: bins,
            nearest,
        }
    }

    /// True for a label volume's tables: samples take the nearest voxel, never a blend of ids.
    pub fn nearest(&self) -> bool {
        self.nearest
    }

    /// Largest extinction any lookup of a value in `[a, b]` can return (0 for an empty range,
    /// `a > b`). O(1).
    #[inline]
    pub fn max_sigma(&self, a: f64, b: f64) -> f32 {
        match self.bins(a, b) {
            Some((ia, ib)) => self.max_query.query(ia, ib),
            None => 0.0,
        }
    }

    /// How much the TF can change per unit of TF key for values in `[a, b]` (0 for an empty
    /// range): the largest `|d sigma/dk| + sigma |d c/dk|` there, in extinction per world length
    /// per key unit. A value error `e` (in key units) changes a step's extinction and emitted
    /// colour by at most about `e` times this. O(1).
    #[inline]
    pub fn change_rate(&self, a: f64, b: f64) -> f32 {
        match self.bins(a, b) {
            Some((ia, ib)) => self.slope_query.query(ia, ib),
            None => 0.0,
        }
    }

    /// The table bins a lookup of a value in `[a, b]` can touch.
    #[inline]
    fn bins(&self, a: f64, b: f64) -> Option<(usize, usize)> {
        if a > b || a.is_nan() || b.is_nan() {
            return None;
        }
        let last = self.max_bins - 1;
        let xa = ((a - self.lo) * self.max_scale).clamp(0.0, self.max_bins as f64);
        let xb = ((b - self.lo) * self.max_scale).clamp(0.0, self.max_bins as f64);
        let ia = (xa.floor() as usize).min(last);
        let ib = (xb.ceil() as usize).saturating_sub(1).clamp(ia, last);
        Some((ia, ib))
    }

    /// Point-sampled `[sigma, r, g, b]` at value `s` (NaN gives zero extinction).
    #[inline(always)]
    pub fn point(&self, s: f32) -> [f32; 4] {
        if s.is_nan() {
            return [0.0; 4];
        }
        let top = (POINT_TABLE_SIZE - 1) as f32;
        let x = ((s - self.offset) * self.point_scale).clamp(0.0, top);
        // x >= 0, so truncation is the floor.
        let c = (x as u32 as f32).min(top - 1.0);
        let f = x - c;
        let i = c as usize;
        // SAFETY: 0 <= i <= POINT_TABLE_SIZE - 2 by the clamps, and the table holds
        // POINT_TABLE_SIZE entries (built in `new`).
        let ((s0, u0), (s1, u1)) = unsafe {
            (
                split_entry(*self.point.get_unchecked(i)),
                split_entry(*self.point.get_unchecked(i + 1)),
            )
        };
        let lerp = |a: f32, b: f32| a + (b - a) * f;
        [
            lerp(s0, s1),
            lerp(u0[0], u1[0]) * COLOR_SCALE,
            lerp(u0[1], u1[1]) * COLOR_SCALE,
            lerp(u0[2], u1[2]) * COLOR_SCALE,
        ]
    }

    /// Pre-integrated `[sigma_avg, r, g, b]` for a step from value `sf` to `sb` (NaN at either
    /// end gives zero extinction). Bilinear in (front, back); the vector kernels compute the same.
    #[inline(always)]
    pub fn preint(&self, sf: f32, sb: f32) -> [f32; 4] {
        if sf.is_nan() || sb.is_nan() {
            return [0.0; 4];
        }
        let n = PREINT_TABLE_SIZE;
        let top = (n - 1) as f32;
        let xf = ((sf - self.offset) * self.preint_scale).clamp(0.0, top);
        let xb = ((sb - self.offset) * self.preint_scale).clamp(0.0, top);
        // xf, xb >= 0, so truncation is the floor.
        let (ci, cj) = ((xf as u32 as f32).min(top - 1.0), (xb as u32 as f32).min(top - 1.0));
        let (fi, fj) = (xf - ci, xb - cj);
        let k = ci as usize * n + cj as usize;
        assert!(self.preint.len() == n * n);
        // SAFETY: ci, cj <= n - 2, so k + n + 1 <= n * n - 1; the table holds n * n entries
        // (asserted above).
        let e = |o: usize| split_entry(unsafe { *self.preint.get_unchecked(k + o) });
        let (e00, e10, e01, e11) = (e(0), e(n), e(1), e(n + 1));
        let (s, q) = ([e00.0, e10.0, e01.0, e11.0], [e00.1, e10.1, e01.1, e11.1]);
        let bilerp = |e00: f32, e10: f32, e01: f32, e11: f32| {
            let a = e00 + (e10 - e00) * fi;
            let b = e01 + (e11 - e01) * fi;
            a + (b - a) * fj
        };
        [
            bilerp(s[0], s[1], s[2], s[3]),
            bilerp(q[0][0], q[1][0], q[2][0], q[3][0]) * COLOR_SCALE,
            bilerp(q[0][1], q[1][1], q[2][1], q[3][1]) * COLOR_SCALE,
            bilerp(q[0][2], q[1][2], q[2][2], q[3][2]) * COLOR_SCALE,
        ]
    }

    /// The optical properties of a step from `sf` to `sb` in the frame's mode (`sf` is ignored
    /// when point-sampling).
    #[inline(always)]
    pub fn step(&self, sf: f32, sb: f32) -> [f32; 4] {
        if self.preintegrated {
            self.preint(sf, sb)
        } else {
            self.point(sb)
        }
    }

    /// True when this frame uses the pre-integration table.
    pub fn preintegrated(&self) -> bool {
        self.preintegrated
    }
}

/// Largest value of one packed colour channel (10 bits).
pub(crate) const COLOR_MAX: u32 = 1023;
/// Packed channel value to colour in `[0, 1]`.
pub(crate) const COLOR_SCALE: f32 = 1.0 / COLOR_MAX as f32;

/// Pack a colour in `[0, 1]^3` into 10 bits per channel (red in bits 0..10, green 10..20, blue
/// 20..30). Rounding error is at most 1/2046 per channel, an eighth of an 8-bit output step.
pub(crate) fn pack_color(c: [f64; 3]) -> u32 {
    let q = |v: f64| (v.clamp(0.0, 1.0) * COLOR_MAX as f64).round() as u32;
    q(c[0]) | q(c[1]) << 10 | q(c[2]) << 20
}

/// One table entry: extinction as `f32` bits in the low half, the packed colour in the high half
/// (so one 64-bit gather reads both).
pub(crate) fn entry(sigma: f64, c: [f64; 3]) -> u64 {
    (sigma as f32).to_bits() as u64 | (pack_color(c) as u64) << 32
}

/// Extinction and unscaled colour channels of an [`entry`].
#[inline(always)]
pub(crate) fn split_entry(e: u64) -> (f32, [f32; 3]) {
    (f32::from_bits(e as u32), unpack_color((e >> 32) as u32))
}

/// The three channels of a packed colour, as unscaled floats (`0.0..=1023.0`).
#[inline(always)]
pub(crate) fn unpack_color(v: u32) -> [f32; 3] {
    [
        (v & COLOR_MAX) as f32,
        (v >> 10 & COLOR_MAX) as f32,
        (v >> 20 & COLOR_MAX) as f32,
    ]
}

/// Build the n x n pre-integration table over keys 0..1 (row = front value, column = back).
fn build_preint(tf: &TransferFunction, n: usize) -> Vec<[f64; 4]> {
    let key = |i: usize| i as f64 / (n - 1) as f64;
    // Breakpoints where sigma or colour change slope.
    let mut breaks: Vec<f64> = tf
        .colors
        .iter()
        .map(|c| c.0)
        .chain(tf.sigma.iter().map(|s| s.0))
        .collect();
    breaks.sort_by(|a, b| a.total_cmp(b));
    // Prefix integrals over keys: [sigma, sigma*r, sigma*g, sigma*b, r, g, b].
    let eval = |k: f64| {
        let s = tf.sigma_at(k);
        let c = tf.color(k);
        [s, s * c[0], s * c[1], s * c[2], c[0], c[1], c[2]]
    };
    let mut prefix = vec![[0f64; 7]; n];
    for i in 1..n {
        let (a, b) = (key(i - 1), key(i));
        let mut acc = prefix[i - 1];
        let mut pts = vec![a];
        pts.extend(breaks.iter().copied().filter(|&k| k > a && k < b));
        pts.push(b);
        for w in pts.windows(2) {
            let (x0, x1) = (w[0], w[1]);
            let (f0, fm, f1) = (eval(x0), eval(0.5 * (x0 + x1)), eval(x1));
            for c in 0..7 {
                acc[c] += (x1 - x0) / 6.0 * (f0[c] + 4.0 * fm[c] + f1[c]);
            }
        }
        prefix[i] = acc;
    }
    let mut table = vec![[0f64; 4]; n * n];
    for i in 0..n {
        for j in 0..n {
            let entry = if i == j {
                let e = eval(key(i));
                [e[0], e[4], e[5], e[6]]
            } else {
                let (p, q) = (prefix[i], prefix[j]);
                let len = key(j) - key(i);
                let d: [f64; 7] = std::array::from_fn(|c| q[c] - p[c]);
                let sigma = d[0] / len;
                if d[0].abs() > 1e-12 * len.abs() {
                    [sigma, d[1] / d[0], d[2] / d[0], d[3] / d[0]]
                } else {
                    [0.0, d[4] / len, d[5] / len, d[6] / len]
                }
            };
            table[i * n + j] = entry;
        }
    }
    table
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn ramp() -> TransferFunction {
        TransferFunction::new(
            vec![(0.0, [0.0, 0.0, 1.0]), (1.0, [1.0, 0.0, 0.0])],
            vec![(0.0, 0.0), (0.5, 0.0), (1.0, 10.0)],
            None,
        )
        .unwrap()
    }

    #[test]
    fn text_format_parses_and_interpolates() {
        let tf = TransferFunction::parse_text("2\n0 0 0 0\n1 1 0.5 0\n3\n0 0\n0.5 4\n1 2\n").unwrap();
        assert_eq!(tf.color(0.5), [0.5, 0.25, 0.0]);
        assert_eq!(tf.sigma_at(0.25), 2.0);
        assert_eq!(tf.sigma_at(0.75), 3.0);
        // Constant outside the keys.
        assert_eq!(tf.sigma_at(-1.0), 0.0);
        assert_eq!(tf.sigma_at(2.0), 2.0);
        assert_eq!(tf.max_sigma(0.1, 0.9), 4.0);
        assert_eq!(tf.max_sigma(0.0, 0.1), tf.sigma_at(0.1));
    }

    #[test]
    fn text_format_rejects_bad_files() {
        for bad in [
            "",
            "1\n0 0 0 0\n",
            "1\n0 0 0 0\n1\n0 -1\n",
            "1\n0 2 0 0\n1\n0 1\n",
            "x",
            "1\n0 0 0 0\n1\n0 1\n9",
        ] {
            assert!(TransferFunction::parse_text(bad).is_err(), "{bad:?} was accepted");
        }
    }

    #[test]
    fn paraview_json_uses_data_units() {
        let j = r#"[{"Name":"x","RGBPoints":[100,0,0,0, 300,1,1,1],"Points":[100,0,0.5,0, 300,0.5,0.5,0]}]"#;
        let tf = TransferFunction::parse_paraview(j).unwrap();
        assert_eq!(tf.native_range, Some([100.0, 300.0]));
        assert_eq!(tf.color(0.5), [0.5; 3]);
        let s = tf.sigma_at(1.0);
        assert!((s - 2f64.ln() * PARAVIEW_SIGMA_SCALE).abs() < 1e-9);
        assert!(TransferFunction::parse_paraview("{}").is_err());
        assert!(TransferFunction::parse_paraview(r#"{"RGBPoints":[1,2]}"#).is_err());
    }

    #[test]
    fn every_preset_loads() {
        for p in PRESETS {
            assert!(TransferFunction::preset(p).is_some(), "{p}");
        }
        assert!(TransferFunction::load("no-such-preset-or-file").is_err());
    }

    #[test]
    fn preintegration_of_a_linear_ramp_is_its_mean() {
        // sigma(k) = 10k on [0,1]: the mean over [a,b] is 5(a+b).
        let tf = TransferFunction::new(vec![(0.0, [1.0; 3])], vec![(0.0, 0.0), (1.0, 10.0)], None).unwrap();
        let t = TfTables::new(&tf, 0.0, 255.0, true);
        let n = (PREINT_TABLE_SIZE - 1) as f32;
        for (a, b) in [(0usize, 255usize), (10, 200), (200, 10), (17, 18), (40, 40)] {
            let (sa, sb) = (a as f32 * 255.0 / n, b as f32 * 255.0 / n);
            let e = t.preint(sa, sb);
            let expect = 5.0 * (a + b) as f32 / n;
            assert!((e[0] - expect).abs() < 1e-4, "{a} {b}: {} vs {expect}", e[0]);
            assert!((e[1] - 1.0).abs() < 1e-5);
        }
    }

    #[test]
    fn preintegrated_colour_is_extinction_weighted() {
        // Red where sigma is 0, blue where sigma is 10: the weighted colour leans to blue.
        let tf = TransferFunction::new(
            vec![(0.0, [1.0, 0.0, 0.0]), (1.0, [0.0, 0.0, 1.0])],
            vec![(0.0, 0.0), (1.0, 10.0)],
            None,
        )
        .unwrap();
        let t = TfTables::new(&tf, 0.0, 1.0, true);
        let e = t.preint(0.0, 1.0);
        // Mean of k*(1-k) / mean of k = (1/6)/(1/2) = 1/3 red, 2/3 blue.
        assert!(
            (e[1] - 1.0 / 3.0).abs() < 1e-5 && (e[3] - 2.0 / 3.0).abs() < 1e-5,
            "{e:?}"
        );
    }

    #[test]
    fn nan_is_transparent() {
        let t = TfTables::new(&ramp(), 0.0, 1.0, true);
        assert_eq!(t.preint(f32::NAN, 1.0)[0], 0.0);
        assert_eq!(t.point(f32::NAN)[0], 0.0);
        assert_eq!(t.max_sigma(f64::INFINITY, f64::NEG_INFINITY), 0.0);
    }

    proptest! {
        #[test]
        fn skipping_query_bounds_every_lookup(a in 0f32..1.0, b in 0f32..1.0, s in 0f32..1.0, t in 0f32..1.0, pre in any::<bool>()) {
            let (lo, hi) = (a.min(b), a.max(b));
            let tables = TfTables::new(&ramp(), 0.0, 1.0, pre);
            let m = tables.max_sigma(lo as f64, hi as f64);
            let (x, y) = (lo + (hi - lo) * s, lo + (hi - lo) * t);
            let e = tables.step(x, y)[0];
            prop_assert!(e <= m + 1e-5, "lookup {} > bound {}", e, m);
            // Zero bound only where the TF is zero on the range (ramp is zero up to 0.5).
            if m == 0.0 {
                prop_assert!(hi <= 0.5 + 1.0 / 255.0);
            }
        }
    }
}
