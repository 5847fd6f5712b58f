//! Issue 17: at a fixed visible content a frame's work and its per-frame memory do not grow with
//! the octree. One `ct` phantom of 226^3 is placed in a 256^3 and in a 1024^3 volume of
//! background (64 times the nodes, two more levels), at offsets that keep every brick of the
//! small dataset's levels a brick of the large one's; the camera frames the phantom the same way
//! in both. Counted work (samples, nodes visited, bricks read) and the frame's memory (bytes
//! read plus per-node bookkeeping) are compared, not wall time (the median is printed).

use std::path::Path;
use voxcast_format::DType;
use voxcast_render::{render, Camera, RenderSettings, RenderStats, TransferFunction};
use voxcast_volume::convert::{convert, ConvertOptions, NoProgress};
use voxcast_volume::generate::{Generator, Kind};
use voxcast_volume::{TreeVolume, VolumeError, VolumeSource};

/// The phantom's edge, and the two volumes' (64 times the bricks, two more levels).
const PHANTOM: u64 = 226;
const SMALL: u64 = 256;
const LARGE: u64 = 1024;
/// Where the phantom starts in each: one brick (B = 16: 15 cells) in, and in the large volume
/// also 15 * 2^5 further, so the small dataset's six levels line up with the large one's. The
/// phantom ends 15 voxels before the small volume's far faces, so both see background around it.
const AT_SMALL: u64 = 15;
const AT_LARGE: u64 = 480 + 15;

/// A phantom of `PHANTOM`^3 placed at `at` in a `dims`^3 volume of its background (0).
struct Embedded {
    phantom: Generator,
    dims: u64,
    at: u64,
}

impl Embedded {
    fn new(dims: u64, at: u64) -> Embedded {
        Embedded::of(Kind::Ct, dims, at)
    }
    fn of(kind: Kind, dims: u64, at: u64) -> Embedded {
        let phantom = Generator::new(kind, [PHANTOM; 3], DType::U8, 4).unwrap();
        Embedded { phantom, dims, at }
    }

    /// The part of the box `[o, o + s)` inside the phantom, in its coordinates.
    fn inside(&self, o: [u64; 3], s: [u64; 3]) -> Option<([u64; 3], [u64; 3])> {
        let lo = [0, 1, 2].map(|a| o[a].max(self.at));
        let hi = [0, 1, 2].map(|a| (o[a] + s[a]).min(self.at + PHANTOM));
        (0..3)
            .all(|a| lo[a] < hi[a])
            .then(|| (lo.map(|v| v - self.at), [0, 1, 2].map(|a| hi[a] - lo[a])))
    }
}

impl VolumeSource for Embedded {
    fn dims(&self) -> [u64; 3] {
        [self.dims; 3]
    }
    fn dtype(&self) -> DType {
        DType::U8
    }
    fn input_bytes(&self) -> u64 {
        0
    }
    fn constant_box(&self, o: [u64; 3], s: [u64; 3]) -> Option<Vec<u8>> {
        match self.inside(o, s) {
            None => Some(vec![0]),
            Some((io, is)) => self.phantom.constant_box(io, is).filter(|v| v == &[0]),
        }
    }
    fn read_box(&self, o: [u64; 3], s: [u64; 3], out: &mut [u8]) -> Result<(), VolumeError> {
        out.fill(0);
        let Some((io, is)) = self.inside(o, s) else {
            return Ok(());
        };
        let mut part = vec![0u8; (is[0] * is[1] * is[2]) as usize];
        self.phantom.read_box(io, is, &mut part)?;
        let at = [0, 1, 2].map(|a| io[a] + self.at - o[a]);
        for z in 0..is[2] {
            for y in 0..is[1] {
                let src = ((z * is[1] + y) * is[0]) as usize;
                let dst = (((z + at[2]) * s[1] + y + at[1]) * s[0] + at[0]) as usize;
                out[dst..dst + is[0] as usize].copy_from_slice(&part[src..src + is[0] as usize]);
            }
        }
        Ok(())
    }
}

fn dataset(dir: &Path, name: &str, source: &dyn VolumeSource) -> (std::path::PathBuf, u64) {
    let out = dir.join(name);
    let opts = ConvertOptions {
        brick: 16,
        threads: Some(2),
        ..Default::default()
    };
    let report = convert(source, &out, &opts, &NoProgress).unwrap();
    (out, report.total_bricks())
}

/// The frame of the phantom (world box of `extent` voxels, phantom's centre at `centre` voxels)
/// and the median wall time of 5 renders (printed, not compared).
fn frame(path: &Path, extent: f64, centre: f64) -> (RenderStats, f64) {
    let vol = TreeVolume::open(path).unwrap();
    // Extinction is per world length and the world is the whole box: scale it with the box, so
    // a voxel of the phantom absorbs the same in both.
    let mut tf = TransferFunction::preset("bone").unwrap();
    for (_, sigma) in tf.sigma.iter_mut() {
        *sigma *= extent / (SMALL - 1) as f64;
    }
    // World coordinates: index / extent - 1/2 (docs/conventions.md); the phantom spans
    // (PHANTOM - 1) voxels, so the same view is the same camera scaled by its share of the box.
    let share = (PHANTOM - 1) as f64 / extent;
    let c = centre / extent - 0.5;
    let cam = Camera::orbit(30.0, 20.0, 2.2 * share, [c; 3], 35.0);
    let s = RenderSettings {
        width: 96,
        height: 96,
        threads: Some(2),
        ..Default::default()
    };
    let stats = render(&vol, &cam, &tf, &s).unwrap().1;
    assert_eq!(vol.read_error(), None);
    let mut times: Vec<f64> = (0..5).map(|_| render(&vol, &cam, &tf, &s).unwrap().1.time_s).collect();
    times.sort_by(f64::total_cmp);
    (stats, times[2])
}

#[test]
fn frame_work_and_memory_do_not_grow_with_the_octree() {
    let dir = tempfile::tempdir().unwrap();
    let (small, n_small) = dataset(dir.path(), "small", &Embedded::new(SMALL, AT_SMALL));
    let (large, n_large) = dataset(dir.path(), "large", &Embedded::new(LARGE, AT_LARGE));
    assert!(n_large > 50 * n_small, "{n_large} vs {n_small} nodes");
    let ((a, time_a), (b, time_b)) = (
        frame(&small, (SMALL - 1) as f64, AT_SMALL as f64 + (PHANTOM - 1) as f64 / 2.0),
        frame(&large, (LARGE - 1) as f64, AT_LARGE as f64 + (PHANTOM - 1) as f64 / 2.0),
    );
    let visits = |s: &RenderStats| s.nodes_skipped + s.nodes_homogeneous + s.bricks_touched;
    let memory = |s: &RenderStats| s.bytes_touched + s.node_state_bytes;
    println!(
        "nodes {n_small} vs {n_large}: samples {} vs {}, node visits {} vs {}, bricks {} vs {}, \
         frame memory {} vs {} bytes (node state {} vs {}), median frame {:.1} vs {:.1} ms",
        a.samples,
        b.samples,
        visits(&a),
        visits(&b),
        a.bricks_touched,
        b.bricks_touched,
        memory(&a),
        memory(&b),
        a.node_state_bytes,
        b.node_state_bytes,
        time_a * 1e3,
        time_b * 1e3
    );
    assert!(a.samples > 100_000, "the phantom is in view: {} samples", a.samples);
    let within = |what: &str, x: u64, y: u64, f: f64| {
        assert!(
            (y as f64) <= f * x as f64 && (x as f64) <= f * y as f64,
            "{what}: {x} vs {y} with 64x the nodes"
        )
    };
    within("samples", a.samples, b.samples, 1.2);
    within("bricks read", a.bricks_touched, b.bricks_touched, 1.2);
    within("frame memory", memory(&a), memory(&b), 1.2);
    // Each packet descends through the large octree's two extra levels and their empty nodes:
    // visits grow with the depth (+31 % here), not the node count, and cost a box test each.
    within("node visits", visits(&a), visits(&b), 1.5);
}

/// A few small objects in a large empty volume: the coarse bricks that hold them have a small
/// RMS error (the objects are a tiny part of them) but a large maximum error. The default frame
/// must not stay on those bricks and lose the objects (it did when the rule used the RMS: an
/// empty image).
#[test]
fn small_objects_in_a_large_empty_volume_are_not_lost_to_lod() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = dataset(dir.path(), "sparse", &Embedded::of(Kind::Sparse, LARGE, AT_LARGE));
    let vol = TreeVolume::open(&path).unwrap();
    let tf = TransferFunction::preset("bone").unwrap();
    let c = (AT_LARGE as f64 + (PHANTOM - 1) as f64 / 2.0) / (LARGE - 1) as f64 - 0.5;
    let cam = Camera::orbit(
        30.0,
        20.0,
        2.2 * (PHANTOM - 1) as f64 / (LARGE - 1) as f64,
        [c; 3],
        35.0,
    );
    let s = RenderSettings {
        width: 96,
        height: 96,
        threads: Some(2),
        ..Default::default()
    };
    let lossless = RenderSettings {
        lod: voxcast_render::Lod::Lossless,
        ..s.clone()
    };
    let (img, stats) = render(&vol, &cam, &tf, &s).unwrap();
    let (reference, ref_stats) = render(&vol, &cam, &tf, &lossless).unwrap();
    let db = voxcast_render::psnr(&img, &reference).unwrap();
    println!(
        "default: {} samples, lossless {}; {db:.1} dB",
        stats.samples, ref_stats.samples
    );
    assert!(ref_stats.samples > 1000, "the objects are in view");
    // The objects cover few pixels, so an empty image is still 47 dB from lossless: count the
    // samples, which the lost objects take with them.
    assert!(
        2 * stats.samples >= ref_stats.samples,
        "the default frame took {} samples where lossless took {} ({db:.1} dB)",
        stats.samples,
        ref_stats.samples
    );
    assert!(db >= 40.0, "the default frame is {db:.1} dB from lossless");
}
