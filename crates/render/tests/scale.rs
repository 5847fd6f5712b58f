//! Issue 17: at a fixed visible content a frame's work and its per-frame memory do not grow with
//! the octree. Two `sparse` volumes show the same four phantoms (positions and sizes scale with
//! the volume, the world box is the same), one with 64 times the other's bricks per level.
//! Counted work (samples, bricks read) and the bytes of the frame's per-node bookkeeping are
//! compared, not wall time.

use std::path::Path;
use voxcast_format::DType;
use voxcast_render::{render, Camera, RenderSettings, RenderStats, TransferFunction};
use voxcast_volume::convert::{convert, ConvertOptions, NoProgress};
use voxcast_volume::generate::{Generator, Kind};
use voxcast_volume::TreeVolume;

fn dataset(dir: &Path, edge: u64) -> (std::path::PathBuf, u64) {
    let out = dir.join(format!("sparse-{edge}"));
    let g = Generator::new(Kind::Sparse, [edge; 3], DType::U8, 4).unwrap();
    let opts = ConvertOptions {
        brick: 16,
        threads: Some(2),
        ..Default::default()
    };
    let report = convert(&g, &out, &opts, &NoProgress).unwrap();
    (out, report.total_bricks())
}

fn frame(path: &Path) -> RenderStats {
    let vol = TreeVolume::open(path).unwrap();
    let tf = TransferFunction::preset("bone").unwrap();
    let cam = Camera::orbit(30.0, 20.0, 2.2, [0.0; 3], 35.0);
    let s = RenderSettings {
        width: 96,
        height: 96,
        threads: Some(2),
        ..Default::default()
    };
    render(&vol, &cam, &tf, &s).unwrap().1
}

#[test]
fn frame_work_and_memory_do_not_grow_with_the_octree() {
    let dir = tempfile::tempdir().unwrap();
    // Bricks of 15 cells: 17^3 and 69^3 level-0 bricks, 64 times as many per level.
    let (small, n_small) = dataset(dir.path(), 256);
    let (large, n_large) = dataset(dir.path(), 1024);
    assert!(n_large > 50 * n_small, "{n_large} vs {n_small} nodes");
    let (a, b) = (frame(&small), frame(&large));
    println!(
        "nodes {n_small} vs {n_large}: samples {} vs {}, bricks {} vs {}, node state {} vs {} bytes",
        a.samples, b.samples, a.bricks_touched, b.bricks_touched, a.node_state_bytes, b.node_state_bytes
    );
    let within = |x: u64, y: u64, f: f64| (y as f64) <= f * x as f64 && (x as f64) <= f * y as f64;
    assert!(
        within(a.samples, b.samples, 1.5),
        "samples {} vs {}",
        a.samples,
        b.samples
    );
    assert!(
        within(a.bricks_touched, b.bricks_touched, 2.0),
        "bricks {} vs {}",
        a.bricks_touched,
        b.bricks_touched
    );
    // Bookkeeping follows the pages of nodes visited (plus 16 bytes per 4096 nodes).
    assert!(
        (b.node_state_bytes as f64) < 4.0 * a.node_state_bytes as f64,
        "node state {} vs {} bytes for {}x the nodes",
        a.node_state_bytes,
        b.node_state_bytes,
        n_large / n_small
    );
}
