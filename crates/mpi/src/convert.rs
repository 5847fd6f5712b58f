//! Parallel conversion ([`convert`]): the converter's collective step
//! ([`voxcast_volume::convert::Group`]) over a [`Transport`], so `voxcast convert --mpi` makes,
//! with every rank of a job, the dataset one process makes (docs/mpi.md).

use crate::error::MpiError;
use crate::transport::{tag, Transport};
use std::cell::Cell;
use std::path::Path;
use voxcast_volume::convert::{convert_group, ConvertOptions, ConvertReport, Group, Progress};
use voxcast_volume::{VolumeError, VolumeSource};

/// The ranks of a [`Transport`] as a conversion [`Group`]: each step sends this rank's message
/// to every other rank and waits for theirs, at most the transport's timeout.
pub struct TransportGroup<'a, T: Transport> {
    t: &'a T,
    steps: Cell<usize>,
}

impl<'a, T: Transport> TransportGroup<'a, T> {
    /// The group of `t`'s ranks.
    pub fn new(t: &'a T) -> Self {
        TransportGroup { t, steps: Cell::new(0) }
    }
}

impl<T: Transport> Group for TransportGroup<'_, T> {
    fn rank(&self) -> usize {
        self.t.rank()
    }

    fn size(&self) -> usize {
        self.t.size()
    }

    fn all_gather(&self, mine: Vec<u8>) -> Result<Vec<Vec<u8>>, VolumeError> {
        let step = self.steps.get();
        self.steps.set(step + 1);
        let me = self.t.rank();
        // The fault tests' hook, once level 0 is built (step 1 is the set-up).
        if step == 1 {
            crate::frame::fault_hook(me);
        }
        let others: Vec<usize> = (0..self.t.size()).filter(|&q| q != me).collect();
        let sends = others.iter().map(|&q| (q, mine.clone())).collect();
        let mut got = self.t.exchange(tag::CONVERT, sends, &others).map_err(|e| match e {
            MpiError::Remote { rank, message } => VolumeError::Rank { rank, message },
            e => VolumeError::Invalid(e.to_string()),
        })?;
        got.insert(me, mine);
        Ok(got)
    }
}

/// Convert with every rank of `t` ([`convert_group`]): `source` is this rank's copy of the
/// input, or why it could not open it. Rank 0 publishes; every rank returns the report.
pub fn convert<T: Transport>(
    t: &T,
    source: Result<&dyn VolumeSource, String>,
    out_dir: &Path,
    opts: &ConvertOptions,
    progress: &dyn Progress,
) -> Result<ConvertReport, VolumeError> {
    convert_group(source, out_dir, opts, progress, &TransportGroup::new(t))
}
