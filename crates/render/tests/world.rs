//! Issue 21: `--world physical`. A volume sampled on a rotated and sheared grid, rendered in
//! the physical world, shows what an axis-aligned copy resampled from the same function shows
//! in the default world.

use voxcast_format::{DType, Header, Layout};
use voxcast_render::{psnr, render, Camera, Lod, RenderSettings, TransferFunction, World};
use voxcast_volume::convert::{convert, ConvertOptions, NoProgress};
use voxcast_volume::{MemorySource, TreeVolume, VolumeError, VolumeSource};

/// A memory source that states an affine.
struct Oriented {
    inner: MemorySource,
    affine: [[f64; 4]; 3],
}

impl VolumeSource for Oriented {
    fn dims(&self) -> [u64; 3] {
        self.inner.dims()
    }
    fn dtype(&self) -> DType {
        self.inner.dtype()
    }
    fn spacing(&self) -> [f64; 3] {
        std::array::from_fn(|k| (0..3).map(|r| self.affine[r][k].powi(2)).sum::<f64>().sqrt())
    }
    fn affine(&self) -> Option<[[f64; 4]; 3]> {
        Some(self.affine)
    }
    fn input_bytes(&self) -> u64 {
        self.inner.input_bytes()
    }
    fn read_box(&self, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> Result<(), VolumeError> {
        self.inner.read_box(origin, size, out)
    }
}

/// Smooth blobs in physical space, zero far from their centres (and so near the volume's faces).
fn field(p: [f64; 3]) -> f64 {
    let blobs = [
        ([2.0, 1.0, 10.0], 6.0, 50000.0),
        ([-5.0, 3.0, 14.0], 4.0, 40000.0),
        ([3.0, -6.0, 6.0], 3.5, 60000.0),
    ];
    blobs
        .iter()
        .map(|(c, r, a)| {
            let d2: f64 = (0..3).map(|i| (p[i] - c[i]).powi(2)).sum();
            a * (-d2 / (r * r)).exp()
        })
        .sum::<f64>()
        .min(65535.0)
}

fn apply(a: &[[f64; 4]; 3], i: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|r| a[r][0] * i[0] + a[r][1] * i[1] + a[r][2] * i[2] + a[r][3])
}

fn open(dir: &std::path::Path, name: &str, src: &dyn VolumeSource) -> TreeVolume {
    let out = dir.join(name);
    let opts = ConvertOptions {
        brick: 16,
        layout: Layout::Morton,
        threads: Some(2),
        ..Default::default()
    };
    convert(src, &out, &opts, &NoProgress).unwrap();
    TreeVolume::open(&out).unwrap()
}

#[test]
fn a_rotated_volume_in_the_physical_world_matches_its_axis_aligned_resampling() {
    let dir = tempfile::tempdir().unwrap();
    // 25 degrees about z, 10 about x, anisotropic voxels and a shear of z into x.
    let (a, b) = (25f64.to_radians(), 10f64.to_radians());
    let rz = [[a.cos(), -a.sin(), 0.0], [a.sin(), a.cos(), 0.0], [0.0, 0.0, 1.0]];
    let rx = [[1.0, 0.0, 0.0], [0.0, b.cos(), -b.sin()], [0.0, b.sin(), b.cos()]];
    let r: [[f64; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| rz[i][k] * rx[k][j]).sum()));
    let scale = [0.6, 0.7, 0.8];
    let mut affine: [[f64; 4]; 3] = std::array::from_fn(|i| {
        let mut row = [0.0; 4];
        for j in 0..3 {
            row[j] = r[i][j] * scale[j];
        }
        row
    });
    affine[0][2] += 0.08;
    let dims = [48u64, 44, 40];
    // Centre the grid near the blobs.
    let centre = apply(&affine, dims.map(|d| (d - 1) as f64 / 2.0));
    for (row, c) in affine.iter_mut().zip([0.0, -1.0, 10.0].iter().zip(centre)) {
        row[3] = c.0 - c.1;
    }
    let voxels: Vec<u16> = (0..dims[2])
        .flat_map(|z| (0..dims[1]).flat_map(move |y| (0..dims[0]).map(move |x| [x, y, z])))
        .map(|i| field(apply(&affine, i.map(|v| v as f64))).round() as u16)
        .collect();
    let rotated = open(
        dir.path(),
        "rotated",
        &Oriented {
            inner: MemorySource::from_voxels(dims, &voxels),
            affine,
        },
    );
    assert!(!rotated.header().affine_is_diagonal());

    // The axis-aligned copy: the box bounding the rotated grid, finer voxels, the same field
    // inside the rotated grid and 0 outside it.
    let (mut lo, mut hi) = ([f64::MAX; 3], [f64::MIN; 3]);
    for c in 0..8 {
        let p = apply(
            &affine,
            std::array::from_fn(|k| if c >> k & 1 == 1 { (dims[k] - 1) as f64 } else { 0.0 }),
        );
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let n = [72u64, 70, 64];
    let sp: [f64; 3] = std::array::from_fn(|k| (hi[k] - lo[k]) / (n[k] - 1) as f64);
    let aligned_voxels: Vec<u16> = (0..n[2])
        .flat_map(|z| (0..n[1]).flat_map(move |y| (0..n[0]).map(move |x| [x, y, z])))
        .map(|i| field(std::array::from_fn(|k| lo[k] + i[k] as f64 * sp[k])).round() as u16)
        .collect();
    let aligned = open(
        dir.path(),
        "aligned",
        &Oriented {
            inner: MemorySource::from_voxels(n, &aligned_voxels),
            affine: Header::diagonal_affine(sp, lo),
        },
    );

    let tf = TransferFunction::new(
        vec![(0.0, [0.2, 0.4, 1.0]), (0.5, [1.0, 0.6, 0.2]), (1.0, [1.0, 1.0, 1.0])],
        vec![(0.0, 0.0), (0.1, 0.0), (1.0, 30.0)],
        None,
    )
    .unwrap();
    let base = RenderSettings {
        width: 96,
        height: 96,
        threads: Some(2),
        lod: Lod::Lossless,
        ..Default::default()
    };
    let mut worst = f64::INFINITY;
    for (az, el) in [(30.0, 20.0), (110.0, -35.0), (250.0, 60.0)] {
        let cam = Camera::orbit(az, el, 2.0, [0.0; 3], 35.0);
        let (want, _) = render(&aligned, &cam, &tf, &base).unwrap();
        let physical = RenderSettings {
            world: World::Physical,
            ..base.clone()
        };
        let (got, _) = render(&rotated, &cam, &tf, &physical).unwrap();
        let lit = want.pixels.iter().filter(|&&p| p > 40).count();
        assert!(lit > 1500, "the reference barely shows the blobs ({lit} channels)");
        let p = psnr(&got, &want).unwrap_or(f64::INFINITY);
        worst = worst.min(p);
        // Stated floor: both are resamplings of one smooth field (voxels 0.6-0.8 against
        // about 0.4), rendered with the same step in world units.
        assert!(p >= 45.0, "azimuth {az}: {p:.1} dB against the axis-aligned copy");
        // The default world ignores the rotation: far from the reference, so the check bites.
        let (plain, _) = render(&rotated, &cam, &tf, &base).unwrap();
        let q = psnr(&plain, &want).unwrap();
        assert!(
            q < p - 8.0,
            "azimuth {az}: the index world ({q:.1} dB) should not match ({p:.1} dB)"
        );
    }
    eprintln!("worst PSNR of --world physical against the axis-aligned copy: {worst:.1} dB");
}
