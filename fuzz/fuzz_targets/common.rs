// Shared by every fuzz target: write the input where the importer expects it, open it with the
// format forced, and read a few voxels. Any error is fine; a panic, a hang or a huge
// allocation is a bug.
use std::path::Path;
use voxcast_io::{Format, ImportOptions};

pub fn run(format: Format, dir: &Path, input: &Path) {
    let opts = ImportOptions {
        format: Some(format),
        temp_dir: Some(dir.to_path_buf()),
        max_temp_bytes: 16 << 20,
        ..Default::default()
    };
    if let Ok(Some(src)) = voxcast_io::open(input, &opts) {
        let d = src.dims();
        let size = [d[0].min(3), d[1].min(3), d[2].min(3)];
        let mut out = vec![0u8; size.iter().product::<u64>() as usize * src.dtype().size()];
        let _ = src.read_box([0; 3], size, &mut out);
    }
}
