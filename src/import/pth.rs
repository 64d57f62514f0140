//! PyTorch `.pth` checkpoints (the zip format of `torch.save`, either layout: entries under
//! `archive/` as newer torch writes them, or under the file's stem as torch 1.6 did): the
//! state dict through the restricted unpickler, then each tensor read from its storage entry
//! with every size checked against the bytes that are really there before anything is
//! allocated.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

use super::pickle::{state_dict, unpickle, StorageType, TensorRef};
use crate::error::{Error, Result};

/// Largest pickle read (a state dict's pickle is kilobytes; ALIKE's is 20 kB).
const MAX_PICKLE_BYTES: u64 = 64 << 20;
/// Largest tensor accepted, in elements (16 GB of f32 would not be a checkpoint of this field).
const MAX_TENSOR_ELEMENTS: u64 = 1 << 32;

/// A tensor's values, converted to the widest type of its kind.
#[derive(Clone, Debug, PartialEq)]
pub enum Values {
    F32(Vec<f32>),
    I64(Vec<i64>),
}

#[derive(Clone, Debug, PartialEq)]
pub struct PthTensor {
    pub shape: Vec<usize>,
    pub values: Values,
}

/// Reads every tensor of the state dict in `path`.
pub fn read_pth(path: &Path) -> Result<BTreeMap<String, PthTensor>> {
    let bad = |message: String| Error::weights(path.display(), message);
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file))
        .map_err(|e| bad("not a PyTorch zip checkpoint (torch.save's format)".into()).caused_by(e))?;
    let names: Vec<String> = zip.file_names().filter_map(|n| n.ok().map(|n| n.into_owned())).collect();
    let pickles: Vec<String> = names.into_iter().filter(|n| n.ends_with("/data.pkl")).collect();
    let pickle_name = match pickles.as_slice() {
        [one] => one.clone(),
        [] => return Err(bad("no `<prefix>/data.pkl` in the zip: not a torch.save checkpoint".into())),
        _ => return Err(bad(format!("{} pickles in one zip ({})", pickles.len(), pickles.join(", ")))),
    };
    let prefix = pickle_name.trim_end_matches("data.pkl").to_string();
    let pickle = read_entry(&mut zip, &pickle_name, MAX_PICKLE_BYTES).map_err(&bad)?;
    let value = unpickle(&pickle).map_err(|e| bad(format!("{pickle_name}: {e}")))?;
    let tensors = state_dict(&value).map_err(|e| bad(format!("{pickle_name}: {e}")))?;
    let mut out = BTreeMap::new();
    for (name, tensor) in tensors {
        let read = read_tensor(&mut zip, &prefix, &tensor).map_err(|e| bad(format!("tensor `{name}`: {e}")))?;
        out.insert(name, read);
    }
    Ok(out)
}

fn read_entry<R: std::io::Read + std::io::Seek>(
    zip: &mut zip::ZipArchive<R>,
    name: &str,
    limit: u64,
) -> Result<Vec<u8>, String> {
    let entry = zip.by_name(name).map_err(|e| format!("zip entry `{name}`: {e}"))?;
    if entry.size() > limit {
        return Err(format!("zip entry `{name}` holds {} bytes, more than the {limit} expected", entry.size()));
    }
    let mut bytes = Vec::with_capacity(entry.size() as usize);
    entry.take(limit).read_to_end(&mut bytes).map_err(|e| format!("zip entry `{name}`: {e}"))?;
    Ok(bytes)
}

fn read_tensor<R: std::io::Read + std::io::Seek>(
    zip: &mut zip::ZipArchive<R>,
    prefix: &str,
    t: &TensorRef,
) -> Result<PthTensor, String> {
    let elements = t.shape.iter().try_fold(1u64, |acc, &d| acc.checked_mul(d)).filter(|&n| n <= MAX_TENSOR_ELEMENTS);
    let elements = elements.ok_or_else(|| format!("size {:?} is absurd", t.shape))?;
    // The last element the view reads, which must lie inside the storage.
    let extent = t.shape.iter().zip(&t.stride).try_fold(t.offset, |acc, (&d, &s)| {
        d.checked_sub(1).map_or(Some(acc), |last| last.checked_mul(s).and_then(|x| acc.checked_add(x)))
    });
    let within = extent.is_some_and(|last| elements == 0 || last < t.storage.numel);
    if !within {
        return Err(format!(
            "size {:?}, stride {:?} at offset {} reach past its storage of {} elements",
            t.shape, t.stride, t.offset, t.storage.numel
        ));
    }
    let size = t.storage.kind.size() as u64;
    let name = format!("{prefix}data/{}", t.storage.key);
    let expected = t.storage.numel.checked_mul(size).ok_or("a storage size overflows")?;
    let bytes = read_entry(zip, &name, expected)?;
    if (bytes.len() as u64) < expected {
        return Err(format!(
            "storage `{name}` holds {} bytes, its {} elements need {expected}",
            bytes.len(),
            t.storage.numel
        ));
    }
    let shape: Vec<usize> = t.shape.iter().map(|&d| d as usize).collect();
    let indices = strided_indices(&shape, &t.stride, t.offset);
    let at = |i: u64| &bytes[(i * size) as usize..((i + 1) * size) as usize];
    let values = match t.storage.kind {
        StorageType::F32 => Values::F32(indices.map(|i| f32::from_le_bytes(at(i).try_into().expect("4"))).collect()),
        StorageType::F64 => {
            Values::F32(indices.map(|i| f64::from_le_bytes(at(i).try_into().expect("8")) as f32).collect())
        }
        StorageType::I64 => Values::I64(indices.map(|i| i64::from_le_bytes(at(i).try_into().expect("8"))).collect()),
        StorageType::I32 => {
            Values::I64(indices.map(|i| i32::from_le_bytes(at(i).try_into().expect("4")) as i64).collect())
        }
        other => return Err(format!("{other:?} tensors are not supported (f32, f64, i64, i32 are)")),
    };
    Ok(PthTensor { shape, values })
}

/// Storage indices of a strided view, in row-major order of the view.
fn strided_indices<'a>(shape: &'a [usize], stride: &'a [u64], offset: u64) -> impl Iterator<Item = u64> + 'a {
    let count: usize = shape.iter().product();
    (0..count).map(move |mut flat| {
        let mut index = offset;
        for (&d, &s) in shape.iter().zip(stride).rev() {
            index += (flat % d) as u64 * s;
            flat /= d;
        }
        index
    })
}

#[cfg(test)]
mod tests {
    use super::strided_indices;

    #[test]
    fn strided_views_visit_the_storage_in_view_order() {
        // A [3, 2] view with stride (1, 3): the transpose of a row-major [2, 3].
        let idx: Vec<u64> = strided_indices(&[3, 2], &[1, 3], 0).collect();
        assert_eq!(idx, vec![0, 3, 1, 4, 2, 5]);
        let idx: Vec<u64> = strided_indices(&[3], &[1], 3).collect();
        assert_eq!(idx, vec![3, 4, 5]);
        assert_eq!(strided_indices(&[], &[], 7).collect::<Vec<_>>(), vec![7]);
    }
}
