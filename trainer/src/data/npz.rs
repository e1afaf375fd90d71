//! NumPy `.npz` archives (`np.savez` stored, `np.savez_compressed` deflated) of `.npy` arrays.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

use super::{Array, DataError};

/// Largest array accepted (elements), so a lying header cannot make us allocate without bound.
const MAX_ELEMENTS: usize = 1 << 31;

/// Reads every array of an `.npz` file, keyed by name without the `.npy` suffix.
pub fn read_npz(path: &Path) -> Result<BTreeMap<String, Array>, DataError> {
    let err = |reason: String| DataError::Format {
        path: path.to_path_buf(),
        reason,
    };
    let file = std::fs::File::open(path).map_err(|error| DataError::Io {
        path: path.to_path_buf(),
        error,
    })?;
    // an .npz starts at byte 0; offset detection can be misled by array bytes
    let config = zip::read::Config {
        archive_offset: zip::read::ArchiveOffset::Known(0),
    };
    let mut zip = zip::ZipArchive::with_config(config, std::io::BufReader::new(file))
        .map_err(|e| err(format!("not an .npz (zip) archive: {e}")))?;
    let mut out = BTreeMap::new();
    for i in 0..zip.len() {
        let mut entry = zip
            .by_index(i)
            .map_err(|e| err(format!("zip entry {i}: {e}")))?;
        let name = entry
            .name()
            .map_err(|e| err(format!("zip entry {i} name: {e}")))?
            .to_string();
        let Some(key) = name.strip_suffix(".npy") else {
            continue;
        };
        let mut bytes = Vec::with_capacity(entry.size().min(1 << 30) as usize);
        entry
            .read_to_end(&mut bytes)
            .map_err(|e| err(format!("reading `{name}`: {e}")))?;
        let array = parse_npy(&bytes).map_err(|reason| err(format!("array `{key}`: {reason}")))?;
        out.insert(key.to_string(), array);
    }
    Ok(out)
}

/// Writes arrays as an uncompressed `.npz` of little-endian float32 `.npy` entries (what
/// `np.load` reads; the generated datasets of the tests and examples).
pub fn write_npz(path: &Path, arrays: &BTreeMap<String, Array>) -> Result<(), DataError> {
    let io = |error: std::io::Error| DataError::Io {
        path: path.to_path_buf(),
        error,
    };
    let zerr = |e: zip::result::ZipError| DataError::Format {
        path: path.to_path_buf(),
        reason: e.to_string(),
    };
    let file = std::fs::File::create(path).map_err(io)?;
    let mut zip = zip::ZipWriter::new(std::io::BufWriter::new(file));
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Stored)
        .large_file(true);
    for (name, a) in arrays {
        zip.start_file(format!("{name}.npy"), opts).map_err(zerr)?;
        let shape = match a.shape.as_slice() {
            [n] => format!("({n},)"),
            dims => format!(
                "({})",
                dims.iter()
                    .map(usize::to_string)
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        };
        let data: Vec<u8> = a.data.iter().flat_map(|v| v.to_le_bytes()).collect();
        let bytes = npy_bytes("<f4", &shape, &data);
        std::io::Write::write_all(&mut zip, &bytes).map_err(io)?;
    }
    zip.finish().map_err(zerr)?;
    Ok(())
}

/// A version 1.0 `.npy` file: magic, header dict padded so the data starts on a 64-byte
/// boundary, then `data` as is.
fn npy_bytes(descr: &str, shape: &str, data: &[u8]) -> Vec<u8> {
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend((header.len() as u16).to_le_bytes());
    out.extend(header.as_bytes());
    out.extend(data);
    out
}

/// Parses one `.npy` (format 1.0–3.0, little-endian or byte-sized dtypes, C order).
pub fn parse_npy(bytes: &[u8]) -> Result<Array, String> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err("not a .npy array (bad magic)".into());
    }
    let major = bytes[6];
    let (header_len, start) = match major {
        1 => (usize::from(u16::from_le_bytes([bytes[8], bytes[9]])), 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err("truncated header".into());
            }
            let n = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
            (n as usize, 12)
        }
        v => return Err(format!("unsupported .npy format version {v}")),
    };
    let header = bytes
        .get(start..start + header_len)
        .ok_or("truncated header")?;
    let header = std::str::from_utf8(header).map_err(|_| "header is not text")?;
    let descr = dict_value(header, "descr").ok_or("header has no `descr`")?;
    let descr = descr.trim_matches(|c| c == '\'' || c == '"');
    if dict_value(header, "fortran_order").is_some_and(|v| v.trim() == "True") {
        return Err("Fortran-ordered arrays are not supported (save with C order)".into());
    }
    let shape = parse_shape(header)?;
    let count = shape
        .iter()
        .try_fold(1usize, |acc, d| acc.checked_mul(*d))
        .filter(|n| *n <= MAX_ELEMENTS)
        .ok_or("shape is too large")?;
    let data = &bytes[start + header_len..];
    let (width, convert): (usize, fn(&[u8]) -> f32) = match descr {
        "<f4" => (4, |b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        "<f8" => (8, |b| {
            f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32
        }),
        "|b1" | "|u1" => (1, |b| f32::from(b[0])),
        "|i1" => (1, |b| f32::from(b[0] as i8)),
        "<i4" => (4, |b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32),
        "<i8" => (8, |b| {
            i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32
        }),
        other => {
            return Err(format!(
                "dtype `{other}` is not supported (use float32, float64, bool or int)"
            ));
        }
    };
    if data.len() != count * width {
        return Err(format!(
            "holds {} bytes, shape {shape:?} of `{descr}` needs {}",
            data.len(),
            count * width
        ));
    }
    Ok(Array {
        shape,
        data: data.chunks_exact(width).map(convert).collect(),
    })
}

/// The text after `'key':` up to the next top-level comma or closing brace.
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let at = header.find(&format!("'{key}'"))?;
    let rest = header[at + key.len() + 2..]
        .trim_start()
        .strip_prefix(':')?;
    let mut depth = 0;
    for (i, c) in rest.char_indices() {
        match c {
            '(' => depth += 1,
            ')' => depth -= 1,
            ',' | '}' if depth == 0 => return Some(rest[..i].trim()),
            _ => {}
        }
    }
    None
}

fn parse_shape(header: &str) -> Result<Vec<usize>, String> {
    let v = dict_value(header, "shape").ok_or("header has no `shape`")?;
    let inner = v
        .strip_prefix('(')
        .and_then(|v| v.strip_suffix(')'))
        .ok_or("`shape` is not a tuple")?;
    inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| format!("bad dimension `{s}` in shape"))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn npy(descr: &str, shape: &str, data: &[u8]) -> Vec<u8> {
        npy_bytes(descr, shape, data)
    }

    #[test]
    fn parses_the_dtypes_datasets_use() {
        let f: Vec<u8> = [1.5f32, -2.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let a = parse_npy(&npy("<f4", "(2,)", &f)).expect("f4");
        assert_eq!((a.shape, a.data), (vec![2], vec![1.5, -2.0]));
        let d: Vec<u8> = [0.25f64; 6].iter().flat_map(|v| v.to_le_bytes()).collect();
        let a = parse_npy(&npy("<f8", "(3, 2)", &d)).expect("f8");
        assert_eq!(a.shape, vec![3, 2]);
        let a = parse_npy(&npy("|b1", "(3,)", &[1, 0, 1])).expect("bool");
        assert_eq!(a.data, vec![1.0, 0.0, 1.0]);
    }

    #[test]
    fn written_archives_read_back() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("d.npz");
        let arrays = BTreeMap::from([
            (
                "a".to_string(),
                Array {
                    shape: vec![2, 3],
                    data: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
                },
            ),
            (
                "b".to_string(),
                Array {
                    shape: vec![2],
                    data: vec![-1.0, 0.5],
                },
            ),
        ]);
        write_npz(&path, &arrays).expect("writes");
        assert_eq!(read_npz(&path).expect("reads"), arrays);
        let e = read_npz(&dir.path().join("missing.npz"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.npz"), "{e}");
        std::fs::write(&path, b"not a zip").expect("write");
        let e = read_npz(&path).unwrap_err().to_string();
        assert!(e.contains("not an .npz"), "{e}");
    }

    #[test]
    fn rejects_malformed_arrays_with_a_reason() {
        assert!(parse_npy(b"PK\x03\x04").unwrap_err().contains("magic"));
        let short = npy("<f4", "(3,)", &[0; 8]);
        assert!(parse_npy(&short).unwrap_err().contains("needs 12"));
        let huge = npy("<f4", "(4294967296, 4294967296)", &[]);
        assert!(parse_npy(&huge).unwrap_err().contains("too large"));
        let c8 = npy("<c8", "(1,)", &[0; 8]);
        assert!(parse_npy(&c8).unwrap_err().contains("not supported"));
        let mut fortran = npy("<f4", "(1,)", &[0; 4]);
        let at = fortran
            .windows(5)
            .position(|w| w == b"False")
            .expect("header has False");
        fortran[at..at + 5].copy_from_slice(b"True ");
        let e = parse_npy(&fortran).unwrap_err();
        assert!(e.contains("Fortran"), "{e}");
    }
}
