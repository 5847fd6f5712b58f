//! The per-frame brick budget: which bricks a frame may read, chosen so the bytes stay under a cap.
//!
//! A frame under a budget descends from a node to its children only when the node is *refined*:
//! its children's bricks are then *allowed*, and their bytes were reserved from the budget. The
//! top brick is always allowed (the "plus one brick" of the cap), and children that the frame
//! can integrate without reading (skipped as empty, homogeneous, constant) cost nothing. A lane
//! that wants finer data below a node that is not refined integrates the node's own, coarser
//! brick instead. So the bytes a frame touches never exceed `limit + top brick`.
//!
//! The order in which the budget is spent is planned before the frame ([`crate::render`] runs
//! it): probe rays (one per 4x4 pixels) trace the volume with the current allowed set and record,
//! per node they wanted to descend below, the transmittance they arrived with (the thesis's
//! opacity rule: what is still visible matters most). The nodes with the most demand are refined
//! first, with a bonus for nodes whose children are already resident (so a moving camera reuses
//! the page cache), and the probes run again on the refined set until the budget or the demand
//! runs out. During the frame itself, budget that the plan left over is spent on demand (first
//! come, first served) for rays the probes did not see.
//!
//! The same plan, with no cap, is also how a cold LOD frame prefetches: each round's newly
//! allowed bricks are requested from the kernel (madvise WILLNEED) before the next round reads
//! them, so the frame fetches what its rays will use at the levels they will use, instead of the
//! level-0 bricks a transparent ray would want.

use crate::sparse::{NodeCounters, NodeSet};
use crate::transfer::TfTables;
use std::sync::atomic::{AtomicU64, Ordering};
use voxcast_format::Node;
use voxcast_volume::TreeVolume;

/// How many bytes of bricks a frame may read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum Budget {
    /// Half of the memory the system reports available (`MemAvailable`) when the frame
    /// starts, at least [`MIN_AUTO_BUDGET`].
    #[default]
    Auto,
    /// At most this many bytes (plus the top brick, which every frame may read).
    Bytes(u64),
    /// No cap.
    Unlimited,
}

/// The smallest budget `Auto` resolves to.
pub const MIN_AUTO_BUDGET: u64 = 64 << 20;

impl Budget {
    /// The cap in bytes, `None` for unlimited.
    pub fn resolve(self) -> Option<u64> {
        match self {
            Budget::Unlimited => None,
            Budget::Bytes(b) => Some(b),
            Budget::Auto => Some((mem_available().unwrap_or(u64::MAX / 2) / 2).max(MIN_AUTO_BUDGET)),
        }
    }
}

impl std::str::FromStr for Budget {
    type Err = String;
    /// `auto`, `none` / `unlimited`, or a byte count with an optional K/M/G/T suffix (powers of
    /// 1024).
    fn from_str(s: &str) -> Result<Budget, String> {
        let t = s.trim();
        match t.to_ascii_lowercase().as_str() {
            "auto" => return Ok(Budget::Auto),
            "none" | "unlimited" => return Ok(Budget::Unlimited),
            _ => {}
        }
        let (num, mult) = match t.char_indices().last() {
            Some((i, c)) if c.is_ascii_alphabetic() => {
                let m: u64 = match c.to_ascii_uppercase() {
                    'K' => 1 << 10,
                    'M' => 1 << 20,
                    'G' => 1 << 30,
                    'T' => 1 << 40,
                    _ => return Err(format!("budget '{s}': unknown suffix '{c}' (K, M, G or T)")),
                };
                (&t[..i], m)
            }
            _ => (t, 1),
        };
        let n: u64 = num
            .trim()
            .parse()
            .map_err(|_| format!("budget '{s}' is not auto, none or a byte count like 512M"))?;
        n.checked_mul(mult)
            .map(Budget::Bytes)
            .ok_or_else(|| format!("budget '{s}' is too large"))
    }
}

/// `MemAvailable` from /proc/meminfo, in bytes.
fn mem_available() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// Per-node refinement state of one frame under a budget.
pub(crate) struct BudgetState {
    pub limit: u64,
    spent: AtomicU64,
    refined: NodeSet,
    /// Nodes whose on-demand refinement was tried (won or lost) this frame.
    claimed: NodeSet,
    /// Claimed nodes whose refinement did not fit.
    denied: NodeSet,
    allowed: NodeSet,
    /// Planning: transmittance of the lanes that wanted to go below each node, in 2^-20 units
    /// (only nodes of level >= 1 ever get any, and only the visited ones take memory).
    demand: NodeCounters,
    /// During the frame (not the plan): refine on demand from what the plan left.
    on_demand: std::sync::atomic::AtomicBool,
    /// Descents refused for lack of budget.
    pub refused: AtomicU64,
}

const DEMAND_SCALE: f32 = (1 << 20) as f32;

impl BudgetState {
    pub fn new(vol: &TreeVolume, limit: u64) -> BudgetState {
        let n = vol.node_count();
        let s = BudgetState {
            limit,
            spent: AtomicU64::new(0),
            refined: NodeSet::new(n),
            claimed: NodeSet::new(n),
            denied: NodeSet::new(n),
            allowed: NodeSet::new(n),
            demand: NodeCounters::new(n),
            on_demand: false.into(),
            refused: AtomicU64::new(0),
        };
        let top = vol.geometry().node_index(vol.top_level(), [0; 3]) as usize;
        s.allowed.insert(top);
        if !vol.node(top).is_constant() {
            s.spent.store(vol.stored_bytes(top), Ordering::Relaxed);
        }
        s
    }

    /// Bytes the per-node state of this frame holds (sets and demand): it follows the nodes the
    /// frame visits, not the octree's size.
    pub fn allocated_bytes(&self) -> u64 {
        [&self.refined, &self.claimed, &self.denied, &self.allowed]
            .iter()
            .map(|s| s.allocated_bytes())
            .sum::<u64>()
            + self.demand.allocated_bytes()
    }

    /// Bytes reserved so far (the top brick included).
    pub fn spent(&self) -> u64 {
        self.spent.load(Ordering::Relaxed)
    }

    pub fn set_on_demand(&self, on: bool) {
        self.on_demand.store(on, Ordering::Relaxed);
    }

    /// May lanes go below node (`l`, `b`)? Records demand (`weight` = their summed
    /// transmittance) when not; refines on demand when budget is left.
    #[inline]
    pub fn may_descend(
        &self,
        vol: &TreeVolume,
        tables: &TfTables,
        l: usize,
        b: [u64; 3],
        index: usize,
        weight: f32,
    ) -> bool {
        if self.refined.contains(index) {
            return true;
        }
        if !self.on_demand.load(Ordering::Relaxed) {
            self.demand.add(index, (weight * DEMAND_SCALE) as u64);
        } else if self.claimed.insert(index) {
            // This thread decides; others asking meanwhile wait for its answer below.
            let ok = self.try_refine(vol, tables, l, b, index);
            if !ok {
                self.denied.insert(index);
            }
            if ok {
                return true;
            }
        } else {
            while !self.refined.contains(index) && !self.denied.contains(index) {
                std::hint::spin_loop();
            }
            if self.refined.contains(index) {
                return true;
            }
        }
        self.refused.fetch_add(1, Ordering::Relaxed);
        false
    }

    /// Reserve the bytes of a node's children and allow them; false when they do not fit.
    fn try_refine(&self, vol: &TreeVolume, tables: &TfTables, l: usize, b: [u64; 3], index: usize) -> bool {
        let (cost, _) = children_cost(vol, tables, l, b, false);
        let mut cur = self.spent.load(Ordering::Relaxed);
        loop {
            if cur.saturating_add(cost) > self.limit {
                return false;
            }
            match self
                .spent
                .compare_exchange_weak(cur, cur + cost, Ordering::AcqRel, Ordering::Relaxed)
            {
                Ok(_) => break,
                Err(now) => cur = now,
            }
        }
        self.allow_children(vol, tables, l, b, &mut Vec::new());
        self.refined.insert(index);
        true
    }

    /// Allow the children of (`l`, `b`) that cost bytes; returns how many were new.
    fn allow_children(&self, vol: &TreeVolume, tables: &TfTables, l: usize, b: [u64; 3], new: &mut Vec<usize>) {
        let g = vol.geometry();
        for c in 0..8u8 {
            if let Some(child) = g.child(l, b, c) {
                let i = g.node_index(l - 1, child) as usize;
                if costs_bytes(vol.node(i), tables) && self.allowed.insert(i) {
                    new.push(i);
                }
            }
        }
    }

    /// One planning round: refine the nodes with the most demand, highest priority first, until
    /// the next one does not fit. Returns the bricks it allowed; clears the demand.
    pub fn refine_by_demand(&self, vol: &TreeVolume, tables: &TfTables) -> Vec<usize> {
        let g = vol.geometry();
        let mut cands: Vec<(f64, usize, usize, [u64; 3], u64)> = Vec::new();
        for (i, d) in self.demand.drain() {
            if self.refined.contains(i) {
                continue;
            }
            let Some((l, b)) = g.node_position(i as u64) else {
                continue;
            };
            let (cost, resident) = children_cost(vol, tables, l, b, true);
            // Resident children are cheap to use: double their parent's priority.
            let resident_share = if cost > 0 { resident as f64 / cost as f64 } else { 1.0 };
            cands.push((d as f64 * (1.0 + resident_share), i, l, b, cost));
        }
        cands.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        let mut new = Vec::new();
        for (_, i, l, b, cost) in cands {
            let spent = self.spent();
            if spent.saturating_add(cost) > self.limit {
                break;
            }
            self.spent.store(spent + cost, Ordering::Relaxed);
            self.allow_children(vol, tables, l, b, &mut new);
            self.refined.insert(i);
        }
        new
    }
}

/// Whether the frame reads this node's brick when it visits it (not skipped as empty for the TF,
/// not a homogeneous subtree, not a constant brick).
fn costs_bytes(node: &Node, tables: &TfTables) -> bool {
    !node.is_constant() && !node.is_homogeneous() && tables.max_sigma(node.range_min, node.range_max) != 0.0
}

/// Bytes of the children of (`l`, `b`) that a frame would read, and (when `residency`) how many
/// of those bytes are resident now.
fn children_cost(vol: &TreeVolume, tables: &TfTables, l: usize, b: [u64; 3], residency: bool) -> (u64, u64) {
    let g = vol.geometry();
    let (mut cost, mut resident) = (0, 0);
    for c in 0..8u8 {
        if let Some(child) = g.child(l, b, c) {
            let index = g.node_index(l - 1, child) as usize;
            let node = vol.node(index);
            if costs_bytes(node, tables) {
                // An edge brick costs only its valid voxels.
                let bytes = vol.stored_bytes(index);
                cost += bytes;
                if residency && vol.is_resident(index) {
                    resident += bytes;
                }
            }
        }
    }
    (cost, resident)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn budgets_parse() {
        assert_eq!("auto".parse::<Budget>(), Ok(Budget::Auto));
        assert_eq!("none".parse::<Budget>(), Ok(Budget::Unlimited));
        assert_eq!("512M".parse::<Budget>(), Ok(Budget::Bytes(512 << 20)));
        assert_eq!("2g".parse::<Budget>(), Ok(Budget::Bytes(2 << 30)));
        assert_eq!("1000".parse::<Budget>(), Ok(Budget::Bytes(1000)));
        assert!("12X".parse::<Budget>().is_err());
        assert!("-1".parse::<Budget>().is_err());
        assert!("99999999999T".parse::<Budget>().is_err());
    }

    #[test]
    fn auto_resolves_to_at_least_the_minimum() {
        assert!(Budget::Auto.resolve().unwrap() >= MIN_AUTO_BUDGET);
        assert_eq!(Budget::Unlimited.resolve(), None);
        assert_eq!(Budget::Bytes(7).resolve(), Some(7));
    }
}
