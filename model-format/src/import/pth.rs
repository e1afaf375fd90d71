//! `.pth` files as `torch.save` writes them: a zip archive with `<name>/data.pkl` (the pickled
//! state_dict) and one raw little-endian storage per tensor under `<name>/data/<key>`.

use std::collections::{BTreeMap, HashMap};
use std::io::{Cursor, Read};
use std::path::Path;

use super::ImportError;
use super::pickle::{TensorRef, Value, unpickle};
use crate::weights::Tensor;

/// Entries larger than this are refused before they are read.
const MAX_ENTRY_BYTES: u64 = 512 << 20;

/// Reads the state_dict of a `.pth` archive (`bytes` is the whole file, `path` names it in
/// errors). Only contiguous F32 tensors are accepted.
pub fn read_pth(path: &Path, bytes: &[u8]) -> Result<BTreeMap<String, Tensor>, ImportError> {
    let container = |reason: String| ImportError::Container {
        path: path.to_path_buf(),
        reason,
    };
    // archives start at byte 0; zip's offset detection can be misled by tensor bytes that
    // look like a central-directory signature (it rejected the upstream behaviour checkpoint)
    let config = zip::read::Config {
        archive_offset: zip::read::ArchiveOffset::Known(0),
    };
    let mut zip = zip::ZipArchive::with_config(config, Cursor::new(bytes))
        .map_err(|e| container(format!("not a PyTorch zip archive: {e}")))?;
    let pkl_names: Vec<String> = zip
        .file_names()
        .filter_map(|n| n.ok().map(|n| n.into_owned()))
        .filter(|n| n.ends_with("data.pkl") && n.matches('/').count() == 1)
        .collect();
    let pkl = match pkl_names.as_slice() {
        [one] => one.clone(),
        [] => {
            return Err(container(
                "no `<name>/data.pkl` entry in the archive".into(),
            ));
        }
        _ => return Err(container("more than one `data.pkl` in the archive".into())),
    };
    let root = pkl.trim_end_matches("data.pkl").to_string();
    let mut read_entry = |name: &str| -> Result<Vec<u8>, ImportError> {
        let mut f = zip
            .by_name(name)
            .map_err(|e| container(format!("entry `{name}`: {e}")))?;
        if f.size() > MAX_ENTRY_BYTES {
            return Err(container(format!(
                "entry `{name}` is {} bytes, over the {MAX_ENTRY_BYTES}-byte limit",
                f.size()
            )));
        }
        let mut buf = Vec::with_capacity(f.size() as usize);
        f.by_ref()
            .take(MAX_ENTRY_BYTES)
            .read_to_end(&mut buf)
            .map_err(|e| container(format!("entry `{name}`: {e}")))?;
        Ok(buf)
    };
    if let Ok(order) = read_entry(&format!("{root}byteorder"))
        && order.trim_ascii() != b"little"
    {
        return Err(container(format!(
            "byteorder is {:?}; only little-endian archives are supported",
            String::from_utf8_lossy(&order)
        )));
    }
    let program = read_entry(&pkl)?;
    let value = unpickle(&program).map_err(|e| container(format!("`{pkl}`: {e}")))?;
    let Value::Dict(items) = value else {
        return Err(container(
            "the pickled object is not a dict of tensors (save `model.state_dict()`)".into(),
        ));
    };
    let mut storages: HashMap<String, Vec<u8>> = HashMap::new();
    let mut out = BTreeMap::new();
    for (k, v) in items {
        let (Value::Str(name), Value::Tensor(t)) = (k, v) else {
            return Err(container(
                "the state_dict holds a non-tensor entry (save `model.state_dict()`)".into(),
            ));
        };
        if !storages.contains_key(&t.key) {
            let data = read_entry(&format!("{root}data/{}", t.key))?;
            storages.insert(t.key.clone(), data);
        }
        let storage = &storages[&t.key];
        let tensor =
            materialize(&t, storage).map_err(|e| container(format!("tensor `{name}`: {e}")))?;
        if out.insert(name.clone(), tensor).is_some() {
            return Err(container(format!("tensor `{name}` appears twice")));
        }
    }
    Ok(out)
}

fn materialize(t: &TensorRef, storage: &[u8]) -> Result<Tensor, String> {
    if t.kind != "FloatStorage" {
        return Err(format!(
            "storage type {} is not supported; convert the model with `.float()` first",
            t.kind
        ));
    }
    if t.shape.len() != t.stride.len() {
        return Err("size and stride differ in rank".into());
    }
    // row-major contiguous strides are the only layout accepted (state_dicts are contiguous)
    let mut expect = 1u64;
    for (dim, stride) in t.shape.iter().zip(&t.stride).rev() {
        if *dim > 1 && *stride != expect {
            return Err(format!(
                "non-contiguous layout (size {:?}, stride {:?}); call `.contiguous()` before saving",
                t.shape, t.stride
            ));
        }
        expect = expect.checked_mul(*dim).ok_or("size overflows")?;
    }
    let start = t.offset.checked_mul(4).ok_or("offset overflows")?;
    let end = expect
        .checked_mul(4)
        .and_then(|n| n.checked_add(start))
        .ok_or("size overflows")?;
    if end > storage.len() as u64 {
        return Err(format!(
            "needs bytes {start}..{end} of a {}-byte storage",
            storage.len()
        ));
    }
    let data = storage[start as usize..end as usize]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    let shape = t
        .shape
        .iter()
        .map(|&d| usize::try_from(d).map_err(|_| "dimension overflows".to_string()))
        .collect::<Result<_, _>>()?;
    Ok(Tensor { shape, data })
}
