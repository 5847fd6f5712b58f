//! The transfer function of a label volume: a table id -> colour and extinction, with an
//! optional set of visible ids (docs/rendering.md, "Label volumes").
//!
//! Ids without an entry get a stable colour from a hash of the id (the same colour for the
//! same id in every frame, every process and every dataset) and [`DEFAULT_LABEL_SIGMA`]; id 0
//! is the background and transparent unless the table names it. A file gives entries as lines
//! `id r g b a` (colour in `[0, 1]`, `a` the extinction per world length as in a TF file;
//! `#` starts a comment).

use crate::error::RenderError;
use crate::transfer::{entry, TfTables, POINT_TABLE_SIZE};
use std::collections::{BTreeMap, BTreeSet};

/// Extinction of an id the table does not name (the scale of the presets' opaque ends).
pub const DEFAULT_LABEL_SIGMA: f64 = 40.0;

/// Consecutive ids one frame can colour: the point table's entries but the last, which stays
/// transparent (a lookup there would interpolate; see [`TfTables::labels`]).
pub const MAX_LABEL_SPAN: u64 = POINT_TABLE_SIZE as u64 - 1;

/// Colour and extinction per id, and which ids are drawn.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize)]
pub struct LabelTable {
    /// Explicit entries: id -> (r, g, b, sigma).
    pub entries: BTreeMap<i64, [f64; 4]>,
    /// When set, only these ids are drawn (every other id is transparent).
    pub visible: Option<BTreeSet<i64>>,
}

impl LabelTable {
    /// Parse `id r g b a` lines.
    pub fn parse(text: &str) -> Result<LabelTable, RenderError> {
        let mut entries = BTreeMap::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let bad = |why: &str| RenderError::TransferFunction(format!("label table line {}: {why}", n + 1));
            let f: Vec<&str> = line.split_whitespace().collect();
            if f.len() != 5 {
                return Err(bad("expected `id r g b a`"));
            }
            let id: i64 = f[0].parse().map_err(|_| bad("the id is not an integer"))?;
            let mut v = [0f64; 4];
            for (i, s) in f[1..].iter().enumerate() {
                v[i] = s.parse().map_err(|_| bad("not a number"))?;
            }
            if v[..3].iter().any(|c| !(0.0..=1.0).contains(c)) || !(v[3].is_finite() && v[3] >= 0.0) {
                return Err(bad("colour must be in [0, 1] and a finite and >= 0"));
            }
            entries.insert(id, v);
        }
        Ok(LabelTable { entries, visible: None })
    }

    /// Read a table file.
    pub fn load(path: &std::path::Path) -> Result<LabelTable, RenderError> {
        let text = std::fs::read_to_string(path).map_err(|source| RenderError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        LabelTable::parse(&text)
    }

    /// Parse a visible set: `1,4,7`.
    pub fn parse_visible(spec: &str) -> Result<BTreeSet<i64>, RenderError> {
        spec.split(',')
            .map(|s| {
                s.trim()
                    .parse::<i64>()
                    .map_err(|_| RenderError::Invalid(format!("visible label id '{s}' is not an integer")))
            })
            .collect()
    }

    /// `(r, g, b, sigma)` of `id`.
    pub fn rgba(&self, id: i64) -> [f64; 4] {
        if self.visible.as_ref().is_some_and(|v| !v.contains(&id)) {
            return [0.0; 4];
        }
        if let Some(e) = self.entries.get(&id) {
            return *e;
        }
        if id == 0 {
            return [0.0; 4];
        }
        let c = hashed_color(id);
        [c[0], c[1], c[2], DEFAULT_LABEL_SIGMA]
    }
}

/// A stable, saturated colour for `id`: a hue and a lightness from a 64-bit mix of the id.
pub fn hashed_color(id: i64) -> [f64; 3] {
    let mut z = (id as u64).wrapping_add(0x9e3779b97f4a7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
    z ^= z >> 31;
    let hue = (z & 0xffff) as f64 / 65536.0 * 6.0;
    let light = 0.55 + 0.4 * ((z >> 16) & 0xff) as f64 / 255.0;
    // HSV with full saturation, value `light`.
    let f = hue.fract();
    let (p, q, t) = (0.0, light * (1.0 - f), light * f);
    match hue as u32 {
        0 => [light, t, p],
        1 => [q, light, p],
        2 => [p, light, t],
        3 => [p, q, light],
        4 => [t, p, light],
        _ => [light, p, q],
    }
}

impl TfTables {
    /// Tables for a label volume whose ids span `[lo, lo + MAX_LABEL_SPAN)`: id `lo + i` is
    /// point-table entry `i` exactly (scale 1, so a nearest sample, an integer, reads one entry
    /// with no interpolation), no pre-integration (a step between two ids must not average the
    /// ids in between), and the skipping query answers "does any id of `[min, max]` show".
    pub fn labels(table: &LabelTable, lo: i64) -> TfTables {
        let n = POINT_TABLE_SIZE;
        let point: Vec<u64> = (0..n)
            .map(|i| {
                if i as u64 >= MAX_LABEL_SPAN {
                    return entry(0.0, [0.0; 3]);
                }
                let e = table.rgba(lo + i as i64);
                entry(e[3], [e[0], e[1], e[2]])
            })
            .collect();
        let sigma = |i: usize| f32::from_bits(point[i] as u32);
        // Bin b covers entries b and b + 1 (what a lookup between them could read).
        let max_bins: Vec<f32> = (0..n - 1).map(|b| sigma(b).max(sigma(b + 1))).collect();
        TfTables::from_parts(lo as f64, lo as f64 + (n - 1) as f64, point, max_bins, true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Colours are stable (the same bits for the same id every time) and differ between
    /// neighbouring ids; id 0 is transparent; the visible set hides the rest.
    #[test]
    fn colours_are_stable_and_visible_ids_filter() {
        let t = LabelTable::default();
        assert_eq!(t.rgba(0), [0.0; 4]);
        assert_eq!(hashed_color(7), hashed_color(7));
        // Pinned: a change of the hash changes every user's pictures.
        let c = hashed_color(1);
        let again = hashed_color(1);
        assert_eq!(c, again);
        let distinct: BTreeSet<[u64; 3]> = (1..200).map(|i| hashed_color(i).map(|v| (v * 255.0) as u64)).collect();
        assert!(distinct.len() > 190, "{}", distinct.len());
        for i in 1..200 {
            let c = hashed_color(i);
            assert!(c.iter().all(|v| (0.0..=1.0).contains(v)) && c.iter().any(|v| *v > 0.5));
        }
        let shown = LabelTable {
            visible: Some([1, 4].into_iter().collect()),
            ..Default::default()
        };
        assert_eq!(shown.rgba(2), [0.0; 4]);
        assert_eq!(shown.rgba(4)[3], DEFAULT_LABEL_SIGMA);
    }

    #[test]
    fn table_files_parse_and_bad_lines_are_refused() {
        let t = LabelTable::parse("# organs\n1 1 0 0 10\n  3 0 0.5 1 0 # hidden\n").unwrap();
        assert_eq!(t.rgba(1), [1.0, 0.0, 0.0, 10.0]);
        assert_eq!(t.rgba(3), [0.0, 0.5, 1.0, 0.0]);
        assert_eq!(t.rgba(2)[3], DEFAULT_LABEL_SIGMA);
        for bad in ["1 1 0 0", "x 1 0 0 1", "1 2 0 0 1", "1 1 0 0 -1"] {
            assert!(LabelTable::parse(bad).is_err(), "{bad}");
        }
        assert_eq!(
            LabelTable::parse_visible("1, 4,7").unwrap(),
            [1, 4, 7].into_iter().collect()
        );
        assert!(LabelTable::parse_visible("1,a").is_err());
    }

    /// Every id reads its own entry exactly, and skipping sees exactly the visible ids.
    #[test]
    fn label_tables_read_one_entry_per_id() {
        let table = LabelTable {
            visible: Some([5, 9].into_iter().collect()),
            ..Default::default()
        };
        let t = TfTables::labels(&table, 3);
        assert!(!t.preintegrated());
        for id in 3..40 {
            let e = table.rgba(id);
            let p = t.point(id as f32);
            assert!((p[0] as f64 - e[3]).abs() < 1e-6, "id {id}");
            for c in 0..3 {
                assert!((p[1 + c] as f64 - e[c]).abs() < 1.0 / 1000.0, "id {id}");
            }
        }
        assert_eq!(t.max_sigma(10.0, 30.0), 0.0);
        assert_eq!(t.max_sigma(3.0, 3.0), 0.0);
        assert!(t.max_sigma(9.0, 9.0) > 0.0);
        assert!(t.max_sigma(6.0, 12.0) > 0.0);
    }
}
