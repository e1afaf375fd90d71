//! HDF5 datasets (D4RL's `.hdf5` files, or any file with the same keys at the root), read in
//! pure Rust by `hdf5-reader`: chunked and gzip/shuffle-filtered datasets, float32/float64,
//! integers and h5py's enum-encoded booleans.

use std::collections::BTreeMap;
use std::path::Path;

use hdf5_reader::{Datatype, Hdf5File};

use super::{Array, DataError};

/// The keys a D4RL-layout file must or may hold; other datasets (`infos/*`, `metadata/*`) are
/// not read.
const KEYS: &[&str] = &[
    "observations",
    "actions",
    "rewards",
    "terminals",
    "timeouts",
    "next_observations",
];

/// Reads the D4RL keys present at the root of an HDF5 file.
pub fn read_hdf5(path: &Path) -> Result<BTreeMap<String, Array>, DataError> {
    let err = |reason: String| DataError::Format {
        path: path.to_path_buf(),
        reason,
    };
    if let Err(error) = std::fs::metadata(path) {
        return Err(DataError::Io {
            path: path.to_path_buf(),
            error,
        });
    }
    let file = Hdf5File::open(path).map_err(|e| err(format!("not a readable HDF5 file: {e}")))?;
    let root = file
        .root_group()
        .map_err(|e| err(format!("root group: {e}")))?;
    let mut out = BTreeMap::new();
    for key in KEYS {
        let Ok(ds) = root.dataset(key) else {
            continue;
        };
        let key_err = |reason: String| DataError::Key {
            path: path.to_path_buf(),
            key: (*key).to_string(),
            reason,
        };
        let shape: Vec<usize> = ds.shape().iter().map(|&d| d as usize).collect();
        let bytes = ds
            .read_native_bytes()
            .map_err(|e| key_err(format!("cannot be read: {e}")))?;
        let data = to_f32(ds.dtype(), &bytes).map_err(key_err)?;
        if data.len() != shape.iter().product::<usize>() {
            return Err(key_err(format!(
                "holds {} values for shape {shape:?}",
                data.len()
            )));
        }
        out.insert((*key).to_string(), Array { shape, data });
    }
    Ok(out)
}

/// Native-endian element bytes of a numeric datatype as f32.
fn to_f32(dtype: &Datatype, bytes: &[u8]) -> Result<Vec<f32>, String> {
    match dtype {
        Datatype::FloatingPoint { size: 4, .. } => Ok(bytes
            .chunks_exact(4)
            .map(|b| f32::from_ne_bytes([b[0], b[1], b[2], b[3]]))
            .collect()),
        Datatype::FloatingPoint { size: 8, .. } => Ok(bytes
            .chunks_exact(8)
            .map(|b| f64::from_ne_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32)
            .collect()),
        Datatype::FixedPoint { size, signed, .. } => {
            let size = usize::from(*size);
            if ![1, 2, 4, 8].contains(&size) {
                return Err(format!("has a {size}-byte integer type"));
            }
            Ok(bytes
                .chunks_exact(size)
                .map(|b| {
                    let mut w = [0u8; 8];
                    w[..size].copy_from_slice(b);
                    let u = u64::from_ne_bytes(w);
                    if *signed {
                        // sign-extend from `size` bytes
                        let shift = 64 - 8 * size as u32;
                        (((u << shift) as i64) >> shift) as f32
                    } else {
                        u as f32
                    }
                })
                .collect())
        }
        // h5py stores numpy booleans as an enum over int8
        Datatype::Enum { base, .. } => to_f32(base, bytes),
        other => Err(format!(
            "has datatype {other:?}; expected floats, integers or booleans"
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hdf5_reader::ByteOrder;

    fn testdata(name: &str) -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../testdata")
            .join(name)
    }

    /// `testdata/d4rl-layout.hdf5` was written by h5py (gzip, chunked, numpy bools, an
    /// `infos/` group) from the same arrays as `d4rl-layout.npz`.
    #[test]
    fn an_h5py_file_reads_like_its_npz_twin() {
        let h = read_hdf5(&testdata("d4rl-layout.hdf5")).expect("hdf5 reads");
        let n = super::super::read_npz(&testdata("d4rl-layout.npz")).expect("npz reads");
        for (k, v) in &n {
            assert_eq!(h.get(k), Some(v), "{k}");
        }
        assert_eq!(h["terminals"].data.iter().filter(|v| **v == 1.0).count(), 1);
        let e = read_hdf5(&testdata("d4rl-layout.npz"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("d4rl-layout.npz") && e.contains("not a readable HDF5"),
            "{e}"
        );
    }

    #[test]
    fn integers_sign_extend() {
        let dt = Datatype::FixedPoint {
            size: 2,
            signed: true,
            byte_order: ByteOrder::LittleEndian,
        };
        let bytes: Vec<u8> = [-3i16, 7].iter().flat_map(|v| v.to_ne_bytes()).collect();
        assert_eq!(to_f32(&dt, &bytes).expect("ints"), vec![-3.0, 7.0]);
    }
}
