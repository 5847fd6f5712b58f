//! Choosing the three spatial axes of an N-dimensional array and a fixed index on the others
//! (`--time`, `--channel`).

use crate::error::ImportError;
use crate::region::Strided;
use crate::ImportOptions;
use std::path::Path;

/// What an axis of an input array means.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AxisKind {
    /// A spatial axis (x, y or z).
    Space,
    /// A time axis, chosen with `--time`.
    Time,
    /// A channel (component, colour, list) axis, chosen with `--channel`.
    Channel,
    /// Any other axis: must have size 1.
    Other,
}

/// One axis of an input array.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Axis {
    /// Elements along the axis.
    pub size: u64,
    /// What the axis means.
    pub kind: AxisKind,
}

/// The result of [`select`]: the 3D layout and, for each of the three axes, which input axis it
/// is (`None` for an added axis of size 1 when the input has fewer than three).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Selection {
    /// Element layout of the chosen 3D volume (offset 0).
    pub layout: Strided,
    /// Input axis of x, y, z.
    pub axes: [Option<usize>; 3],
}

/// Pick three spatial axes from `axes` (fastest first, elements contiguous) and the index on
/// every other axis from `opts`.
pub fn select(path: &Path, axes: &[Axis], opts: &ImportOptions) -> Result<Selection, ImportError> {
    let mut strides = Vec::with_capacity(axes.len());
    let mut s = 1u64;
    for a in axes {
        if a.size == 0 {
            return Err(ImportError::invalid(path, "an axis has size 0"));
        }
        strides.push(s);
        s = s
            .checked_mul(a.size)
            .ok_or_else(|| ImportError::invalid(path, "array size overflows 64 bits"))?;
    }
    let mut base = 0u64;
    for (kind, flag, opt) in [
        (AxisKind::Time, "--time", opts.time),
        (AxisKind::Channel, "--channel", opts.channel),
    ] {
        let of_kind: Vec<usize> = (0..axes.len()).filter(|&i| axes[i].kind == kind).collect();
        let big: Vec<usize> = of_kind.iter().copied().filter(|&i| axes[i].size > 1).collect();
        if big.len() > 1 {
            return Err(ImportError::options(
                path,
                format!("{} axes of size > 1 could be chosen with {flag}: ambiguous", big.len()),
            ));
        }
        match (opt, of_kind.first()) {
            (Some(_), None) => {
                return Err(ImportError::options(
                    path,
                    format!("{flag} given but the input has no such axis"),
                ))
            }
            (Some(i), Some(_)) => {
                let ax = big.first().copied().unwrap_or(of_kind[0]);
                if i >= axes[ax].size {
                    return Err(ImportError::options(
                        path,
                        format!("{flag} {i} is out of range: the axis has {} entries", axes[ax].size),
                    ));
                }
                base += i * strides[ax];
            }
            (None, _) => {
                if let (Some(&ax), AxisKind::Channel) = (big.first(), kind) {
                    return Err(ImportError::Channels {
                        path: path.to_path_buf(),
                        count: axes[ax].size,
                    });
                }
                if let Some(&ax) = big.first() {
                    return Err(ImportError::options(
                        path,
                        format!(
                            "the input has {} entries along a {kind:?} axis: choose one with {flag}",
                            axes[ax].size
                        ),
                    ));
                }
            }
        }
    }
    if let Some(a) = axes.iter().find(|a| a.kind == AxisKind::Other && a.size > 1) {
        return Err(ImportError::unsupported(
            path,
            format!("an extra axis of size {} (neither time nor channel)", a.size),
        ));
    }
    let mut space: Vec<usize> = (0..axes.len()).filter(|&i| axes[i].kind == AxisKind::Space).collect();
    while space.len() > 3 {
        match space.iter().rposition(|&i| axes[i].size == 1) {
            Some(p) => {
                space.remove(p);
            }
            None => {
                return Err(ImportError::unsupported(
                    path,
                    format!("{} spatial axes of size > 1 (at most 3)", space.len()),
                ))
            }
        }
    }
    let mut layout = Strided {
        dims: [1; 3],
        offset: 0,
        base,
        strides: [s; 3],
    };
    let mut which = [None; 3];
    for (k, &i) in space.iter().enumerate() {
        layout.dims[k] = axes[i].size;
        layout.strides[k] = strides[i];
        which[k] = Some(i);
    }
    Ok(Selection { layout, axes: which })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ax(size: u64, kind: AxisKind) -> Axis {
        Axis { size, kind }
    }

    #[test]
    fn channel_first_gives_strided_x() {
        let axes = [
            ax(3, AxisKind::Channel),
            ax(4, AxisKind::Space),
            ax(5, AxisKind::Space),
            ax(6, AxisKind::Space),
        ];
        let opts = ImportOptions {
            channel: Some(2),
            ..Default::default()
        };
        let s = select(Path::new("t"), &axes, &opts).unwrap();
        assert_eq!(s.layout.dims, [4, 5, 6]);
        assert_eq!(s.layout.strides, [3, 12, 60]);
        assert_eq!(s.layout.base, 2);
        let err = select(Path::new("t"), &axes, &ImportOptions::default()).unwrap_err();
        assert!(err.to_string().contains("--channel"), "{err}");
    }

    #[test]
    fn time_last_offsets_whole_volumes() {
        let axes = [
            ax(4, AxisKind::Space),
            ax(5, AxisKind::Space),
            ax(6, AxisKind::Space),
            ax(7, AxisKind::Time),
        ];
        let opts = ImportOptions {
            time: Some(3),
            ..Default::default()
        };
        let s = select(Path::new("t"), &axes, &opts).unwrap();
        assert_eq!(s.layout.base, 3 * 120);
        let opts = ImportOptions {
            time: Some(7),
            ..Default::default()
        };
        assert!(select(Path::new("t"), &axes, &opts).is_err());
    }

    #[test]
    fn two_d_gets_depth_one_and_two_channels_are_ambiguous() {
        let s = select(
            Path::new("t"),
            &[ax(4, AxisKind::Space), ax(5, AxisKind::Space)],
            &ImportOptions::default(),
        )
        .unwrap();
        assert_eq!(s.layout.dims, [4, 5, 1]);
        let axes = [
            ax(2, AxisKind::Channel),
            ax(3, AxisKind::Channel),
            ax(4, AxisKind::Space),
        ];
        let opts = ImportOptions {
            channel: Some(0),
            ..Default::default()
        };
        assert!(select(Path::new("t"), &axes, &opts)
            .unwrap_err()
            .to_string()
            .contains("ambiguous"));
    }
}
