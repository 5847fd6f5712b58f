//! `voxcast info`: describe a dataset (dimensions, type, levels, bricks, value range, size).

use crate::progress::human_bytes;
use serde_json::json;
use std::path::PathBuf;
use voxcast_volume::Access;

#[derive(clap::Args)]
pub struct Args {
    /// The dataset directory.
    pub dataset: PathBuf,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let tv = crate::paths::open_dataset(&a.dataset, Access::Mmap)?;
    let h = tv.header();
    let g = tv.geometry();
    let meta_bytes = h.meta_bytes(g);
    let output = meta_bytes + h.data_bytes;
    let raw = h.raw_bytes();
    // Counted from a stream of the records: the mapped octree is never paged in whole.
    let mut counts = vec![(0u64, 0u64); g.level_count()];
    tv.for_each_node(|i, n| {
        if let Some((l, _)) = g.node_position(i as u64) {
            counts[l].0 += n.is_constant() as u64;
            counts[l].1 += n.is_homogeneous() as u64;
        }
    })?;
    let levels: Vec<_> = g
        .levels()
        .iter()
        .enumerate()
        .map(|(l, lg)| (l, *lg, counts[l].0, counts[l].1))
        .collect();
    let total = g.node_count();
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
            "brick": h.brick,
            "layout": h.layout.name(),
            "value_range": range.map(|r| [r.0, r.1]),
            "levels": levels.iter().map(|(l, lg, c, hom)| json!({
                "level": l, "dims": lg.dims, "bricks": lg.bricks, "brick_count": lg.brick_count(),
                "constant": c, "stored": lg.brick_count() - c, "subtree_homogeneous": hom,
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
            pct(*c, lg.brick_count())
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
