//! Parallel gzip: the input is cut into blocks that are deflated on rayon's
//! threads as separate gzip members, written one after another. RFC 1952
//! allows any number of members in one file, and every reader we care about
//! decodes them as one stream (zlib's gzread, Python's gzip and so nibabel,
//! ITK, flate2's `MultiGzDecoder`). Each block restarts the deflate window,
//! which costs a few hundred bytes per block against one long stream.

use std::io::Write;

use flate2::write::GzEncoder;
use flate2::Compression;
use rayon::prelude::*;

/// Uncompressed bytes per member: large enough that the restart per member
/// costs < 0.1 % of the output, small enough that a 64 MiB volume gives
/// every core several members.
pub const BLOCK_BYTES: usize = 4 << 20;

/// The deflate level the writers use (see BENCHMARKS.md, "Batch output").
pub const LEVEL: u32 = 1;

/// Gzip members for the concatenation of `segments`, in order. Blocks never
/// straddle segments, so a small header segment is its own member.
pub fn compress(segments: &[&[u8]], level: u32) -> Vec<Vec<u8>> {
    let blocks: Vec<&[u8]> = segments
        .iter()
        .flat_map(|s| s.chunks(BLOCK_BYTES))
        .collect();
    blocks
        .par_iter()
        .map(|b| {
            let mut enc = GzEncoder::new(
                Vec::with_capacity(b.len() / 2 + 64),
                Compression::new(level),
            );
            // Writing to a Vec cannot fail.
            enc.write_all(b).expect("gzip into memory");
            enc.finish().expect("gzip into memory")
        })
        .collect()
}
