//! `voxcast info`: describe a dataset (dimensions, type, levels, bricks, value range, size).

use crate::progress::human_bytes;
use serde_json::json;
use std::path::PathBuf;
use voxcast_volume::{Access, TreeVolume};

#[derive(clap::Args)]
pub struct Args {
    /// The dataset directory, or an OME-Zarr image read in place: a folder, an http(s):// URL
    /// or an s3://bucket/path.
    pub dataset: PathBuf,
    /// For an s3:// store: the S3-compatible endpoint (http(s)://host:port); default
    /// AWS_ENDPOINT_URL_S3, then AWS_ENDPOINT_URL, then AWS's own (docs/in-place.md).
    #[arg(long, value_name = "URL")]
    pub s3_endpoint: Option<String>,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    crate::paths::set_s3_endpoint(a.s3_endpoint.clone());
    if crate::paths::is_store(&a.dataset, &crate::paths::classify(&a.dataset)) {
        return run_store(&a);
    }
    let tv = crate::paths::open_dataset(&a.dataset, Access::Mmap)?;
    let channels = if tv.channel_count() > 1 {
        TreeVolume::open_channels(&a.dataset, Access::Mmap)?
    } else {
        vec![tv]
    };
    let tv = &channels[0];
    let h = tv.header();
    let g = tv.geometry();
    let meta_bytes = h.meta_bytes(g);
    let output = meta_bytes + h.data_bytes;
    let raw = h.raw_bytes() * h.channels as u64;
    // Counted from a stream of the records: the mapped octree is never paged in whole. Per
    // channel: stored bricks and bytes, and its own value range.
    let mut counts = vec![(0u64, 0u64); g.level_count()];
    let mut per_channel = Vec::with_capacity(channels.len());
    for ch in &channels {
        let (mut stored, mut bytes) = (0u64, 0u64);
        ch.for_each_node(|i, n| {
            if let Some((l, _)) = g.node_position(i as u64) {
                counts[l].0 += n.is_constant() as u64;
                counts[l].1 += n.is_homogeneous() as u64;
            }
            if !n.is_constant() {
                stored += 1;
                bytes += (ch.brick_indexer(i).voxels() * h.dtype.size()) as u64;
            }
        })?;
        let (lo, hi) = ch.value_range();
        per_channel.push(((lo <= hi).then_some((lo, hi)), stored, bytes));
    }
    let levels: Vec<_> = g
        .levels()
        .iter()
        .enumerate()
        .map(|(l, lg)| (l, *lg, counts[l].0, counts[l].1))
        .collect();
    let total = g.node_count() * h.channels as u64;
    let constant: u64 = levels.iter().map(|l| l.2).sum();
    let pct = |n: u64, d: u64| 100.0 * n as f64 / d.max(1) as f64;
    let range = (h.value_min <= h.value_max).then_some((h.value_min, h.value_max));
    if a.json {
        let v = json!({
            "path": a.dataset.display().to_string(),
            "dims": h.dims,
            "dtype": h.dtype.name(),
            "spacing": h.spacing,
            "origin": h.origin,
            "affine": h.affine,
            "oblique": !h.affine_is_diagonal(),
            "labels": h.labels,
            "channels": h.channels,
            "channel_info": per_channel.iter().enumerate().map(|(c, (r, stored, bytes))| json!({
                "channel": c, "value_range": r.map(|r| [r.0, r.1]), "stored_bricks": stored,
                "data_bytes": bytes,
            })).collect::<Vec<_>>(),
            "brick": h.brick,
            "layout": h.layout.name(),
            "value_range": range.map(|r| [r.0, r.1]),
            "levels": levels.iter().map(|(l, lg, c, hom)| json!({
                "level": l, "dims": lg.dims, "bricks": lg.bricks, "brick_count": lg.brick_count(),
                "constant": c, "stored": lg.brick_count() * h.channels as u64 - c, "subtree_homogeneous": hom,
            })).collect::<Vec<_>>(),
            "bricks": total,
            "stored_bricks": h.stored_bricks,
            "constant_bricks": constant,
            "constant_percent": pct(constant, total),
            "meta_bytes": meta_bytes,
            "data_bytes": h.data_bytes,
            "raw_bytes": raw,
            "percent_of_raw": pct(output, raw),
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!("dataset    {}", a.dataset.display());
    println!("dims       {} x {} x {} {}", h.dims[0], h.dims[1], h.dims[2], h.dtype);
    println!("spacing    {} x {} x {}", h.spacing[0], h.spacing[1], h.spacing[2]);
    println!("origin     {} , {} , {}", h.origin[0], h.origin[1], h.origin[2]);
    let kind = if h.affine_is_diagonal() {
        "axis-aligned"
    } else {
        "rotated or sheared"
    };
    println!("affine     index -> physical, {kind}:");
    for row in &h.affine {
        println!(
            "           [{:>12.6} {:>12.6} {:>12.6} | {:>12.6}]",
            row[0], row[1], row[2], row[3]
        );
    }
    if h.labels {
        println!("labels     yes (pyramid by the most frequent id, nearest sampling)");
    }
    println!("bricks     {}^3, {} layout", h.brick, h.layout);
    match range {
        Some((lo, hi)) => println!("values     {lo} .. {hi} (data min .. max)"),
        None => println!("values     (no finite value)"),
    }
    if h.channels > 1 {
        println!("channels   {} (each its own pyramid)", h.channels);
        for (c, (r, stored, bytes)) in per_channel.iter().enumerate() {
            let r = r.map_or("(no finite value)".to_string(), |(lo, hi)| format!("{lo} .. {hi}"));
            println!(
                "  channel {c:<3} values {r}, {stored} stored bricks ({})",
                human_bytes(*bytes)
            );
        }
    }
    println!("levels     {}", levels.len());
    for (l, lg, c, _) in &levels {
        println!(
            "  level {l:<2} {:>6} x {:>6} x {:>6} voxels, {:>4} x {:>4} x {:>4} = {:>8} bricks, {:>5.1}% homogeneous",
            lg.dims[0],
            lg.dims[1],
            lg.dims[2],
            lg.bricks[0],
            lg.bricks[1],
            lg.bricks[2],
            lg.brick_count(),
            pct(*c, lg.brick_count() * h.channels as u64)
        );
    }
    println!(
        "homogeneous {:.1}% of {total} bricks ({} stored)",
        pct(constant, total),
        h.stored_bricks
    );
    println!(
        "size       {} (metadata {}, data {}) = {:.1}% of raw {}",
        human_bytes(output),
        human_bytes(meta_bytes),
        human_bytes(h.data_bytes),
        pct(output, raw),
        human_bytes(raw)
    );
    Ok(())
}

/// `info` of an OME-Zarr image read in place: what render reads from the store and what it
/// computes.
fn run_store(a: &Args) -> anyhow::Result<()> {
    use voxcast_io::in_place::LevelOrigin;
    let store = crate::paths::open_store(&a.dataset)?;
    let (h, g) = (store.volume.header(), store.volume.geometry());
    let voxel = h.dtype.size() as u64;
    // A computed level's top brick filters everything below it, down to the coarsest store
    // level under it: the bytes a first frame at that level reads.
    let coarsest_read = |l: usize| -> u64 {
        (0..l)
            .rev()
            .find(|&k| matches!(store.levels[k], LevelOrigin::Store { .. }))
            .map_or(0, |k| g.level(k).dims.iter().product::<u64>() * voxel)
    };
    let level_json = |l: usize| match &store.levels[l] {
        LevelOrigin::Store {
            path,
            shape,
            shift,
            halvings,
        } => {
            json!({"from": "store", "path": path, "shape": shape, "shift_voxels": shift, "halvings": halvings})
        }
        LevelOrigin::Computed => json!({"from": "computed", "top_brick_reads_bytes": coarsest_read(l)}),
    };
    if a.json {
        let v = json!({
            "path": a.dataset.display().to_string(),
            "in_place": true,
            "dims": h.dims,
            "dtype": h.dtype.name(),
            "spacing": h.spacing,
            "origin": h.origin,
            "labels": h.labels,
            "brick": h.brick,
            "value_range": (h.value_min <= h.value_max).then_some([h.value_min, h.value_max]),
            "levels": g.levels().iter().enumerate().map(|(l, lg)| {
                let mut o = level_json(l);
                o["level"] = json!(l);
                o["dims"] = json!(lg.dims);
                o["bricks"] = json!(lg.brick_count());
                o
            }).collect::<Vec<_>>(),
            "unused_datasets": store.unused,
            "store_channels": store.channels,
            "store_bytes": store.levels.iter().enumerate().filter(|(_, o)| matches!(o, LevelOrigin::Store { .. }))
                .map(|(l, _)| g.level(l).dims.iter().product::<u64>() * voxel).sum::<u64>(),
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!(
        "store      {} (OME-Zarr, read in place: not converted)",
        a.dataset.display()
    );
    println!("dims       {} x {} x {} {}", h.dims[0], h.dims[1], h.dims[2], h.dtype);
    println!("spacing    {} x {} x {}", h.spacing[0], h.spacing[1], h.spacing[2]);
    println!("origin     {} , {} , {}", h.origin[0], h.origin[1], h.origin[2]);
    if h.labels {
        println!("labels     yes (pyramid by the most frequent id, nearest sampling)");
    }
    println!("bricks     {}^3 (filled from the store's chunks on first use)", h.brick);
    if store.channels > 1 {
        println!(
            "channels   channel 0 of {} (in place reads one; convert the store for all)",
            store.channels
        );
    }
    if h.dtype.is_float() {
        match (h.value_min <= h.value_max).then_some((h.value_min, h.value_max)) {
            Some((lo, hi)) => {
                println!("values     {lo} .. {hi} (estimated from the coarsest store level; --range sets it)")
            }
            None => println!("values     unknown (give render --range LO,HI)"),
        }
    }
    println!("levels     {}", g.level_count());
    for (l, lg) in g.levels().iter().enumerate() {
        let from = match &store.levels[l] {
            LevelOrigin::Store {
                path,
                shape,
                shift,
                halvings,
            } => {
                let mut s = format!("store '{path}'");
                let grid = [0, 1, 2].map(|a| g.level(l - halvings[a] as usize).dims[a]);
                if *shape != grid {
                    s += &format!(
                        " ({} x {} x {}; far layers repeat its last)",
                        shape[0], shape[1], shape[2]
                    );
                }
                if halvings.iter().any(|&h| h > 0) {
                    let axes: Vec<String> = (0..3)
                        .filter(|&a| halvings[a] > 0)
                        .map(|a| match halvings[a] {
                            1 => "xyz"[a..a + 1].to_string(),
                            h => format!("{} {h} times", &"xyz"[a..a + 1]),
                        })
                        .collect();
                    s += &format!(", halved along {}", axes.join(", "));
                }
                if shift.iter().any(|&t| t != 0.0) {
                    s += &format!(
                        ", pixel-centred: placed {} x {} x {} voxels off",
                        shift[0], shift[1], shift[2]
                    );
                }
                s
            }
            LevelOrigin::Computed => format!(
                "computed from level {} (its top brick reads {})",
                l - 1,
                human_bytes(coarsest_read(l))
            ),
        };
        println!(
            "  level {l:<2} {:>6} x {:>6} x {:>6} voxels, {:>8} bricks, {from}",
            lg.dims[0],
            lg.dims[1],
            lg.dims[2],
            lg.brick_count()
        );
    }
    for u in &store.unused {
        println!("  not used: {u}");
    }
    Ok(())
}
