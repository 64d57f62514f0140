//! hloc's HDF5 files as what they are to us: entries (an image's features, a pair's matches),
//! each a group path holding a few small datasets. A file is read whole and written whole,
//! atomically, with entries in sorted order, so the same entries always give the same bytes
//! and an interrupted writer leaves the previous complete file. hdf5-pure writes it: pure
//! Rust, so nothing (no libhdf5) needs installing.

use std::collections::BTreeMap;
use std::path::Path;

use hdf5_pure::{Datatype, DatatypeByteOrder, FloatingPointLayout, GroupBuilder};

use crate::error::{Error, Result};
use crate::output::write_atomic;

/// The element types hloc's files use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Element {
    F16,
    F32,
    I16,
    I64,
}

impl Element {
    fn size(self) -> usize {
        match self {
            Element::F16 | Element::I16 => 2,
            Element::F32 => 4,
            Element::I64 => 8,
        }
    }

    fn datatype(self) -> Datatype {
        match self {
            Element::F16 => Datatype::FloatingPoint {
                size: 2,
                byte_order: DatatypeByteOrder::LittleEndian,
                layout: FloatingPointLayout {
                    bit_offset: 0,
                    bit_precision: 16,
                    exponent_location: 10,
                    exponent_size: 5,
                    mantissa_location: 0,
                    mantissa_size: 10,
                    exponent_bias: 15,
                },
            },
            Element::F32 => hdf5_pure::make_f32_type(),
            Element::I16 => hdf5_pure::make_i16_type(),
            Element::I64 => hdf5_pure::make_i64_type(),
        }
    }

    fn of(datatype: &Datatype) -> Option<Self> {
        [Element::F16, Element::F32, Element::I16, Element::I64].into_iter().find(|e| &e.datatype() == datatype)
    }
}

/// One dataset: little-endian elements and their shape.
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    pub element: Element,
    pub shape: Vec<usize>,
    pub bytes: Vec<u8>,
}

impl Array {
    pub fn f32(shape: Vec<usize>, values: &[f32], half: bool) -> Self {
        if half {
            let bytes = values.iter().flat_map(|v| half::f16::from_f32(*v).to_le_bytes()).collect();
            Self { element: Element::F16, shape, bytes }
        } else {
            Self { element: Element::F32, shape, bytes: values.iter().flat_map(|v| v.to_le_bytes()).collect() }
        }
    }

    pub fn i16(values: &[i16]) -> Self {
        Self {
            element: Element::I16,
            shape: vec![values.len()],
            bytes: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    pub fn i64(values: &[i64]) -> Self {
        Self {
            element: Element::I64,
            shape: vec![values.len()],
            bytes: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The values as f32 (from f16 or f32); None for integer data.
    pub fn to_f32(&self) -> Option<Vec<f32>> {
        match self.element {
            Element::F32 => {
                Some(self.bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
            }
            Element::F16 => {
                Some(self.bytes.chunks_exact(2).map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32()).collect())
            }
            _ => None,
        }
    }

    /// The values as i64 (from i16 or i64); None for float data.
    pub fn to_i64(&self) -> Option<Vec<i64>> {
        match self.element {
            Element::I16 => Some(self.bytes.chunks_exact(2).map(|b| i16::from_le_bytes([b[0], b[1]]) as i64).collect()),
            Element::I64 => {
                Some(self.bytes.chunks_exact(8).map(|b| i64::from_le_bytes(b.try_into().expect("8 bytes"))).collect())
            }
            _ => None,
        }
    }
}

/// An entry's datasets by name.
pub type Entry = BTreeMap<String, Array>;

/// What a file holds: the features of images (`man extract`, hloc's `features.h5`) or the
/// matches of pairs (`man match-pairs`, hloc's `matches.h5`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Features,
    Matches,
}

impl Kind {
    const ALL: [Kind; 2] = [Kind::Features, Kind::Matches];

    pub fn name(self) -> &'static str {
        match self {
            Kind::Features => "features",
            Kind::Matches => "matches",
        }
    }

    /// The dataset every entry of this kind has.
    fn dataset(self) -> &'static str {
        match self {
            Kind::Features => "keypoints",
            Kind::Matches => "matches0",
        }
    }

    /// The command that writes files of this kind.
    fn command(self) -> &'static str {
        match self {
            Kind::Features => "man extract",
            Kind::Matches => "man match-pairs",
        }
    }
}

/// What made a file, setting by setting (detector, model, …): a resumed run or a merge must
/// have made its entries the same way.
pub type Settings = BTreeMap<String, String>;

/// The root attributes MAN records: the kind, and the settings as a JSON object.
const KIND: &str = "man.kind";
const SETTINGS: &str = "man.settings";

/// A whole file: entries by group path (`a/b.jpg` nests `b.jpg` in group `a`, as h5py does),
/// and the root group's string attributes (hloc's readers look at datasets only).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct H5File {
    pub entries: BTreeMap<String, Entry>,
    pub attributes: BTreeMap<String, String>,
}

impl H5File {
    /// Reads `path`; a file that does not exist is empty. An unreadable or foreign file is an
    /// error that names it (and is never overwritten).
    pub fn open(path: &Path) -> Result<Self> {
        let meta = match std::fs::metadata(path) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Self::default()),
            meta => meta.map_err(|e| Error::io(path, e))?,
        };
        let bad = |what: String| Error::data(path.display(), what);
        if !meta.is_file() {
            let kind = if meta.is_dir() { "a folder" } else { crate::output::special_kind(&meta) };
            return Err(bad(format!("is {kind}, not an HDF5 file")));
        }
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let file = hdf5_pure::File::from_bytes(bytes).map_err(|e| bad(format!("not a readable HDF5 file ({e})")))?;
        let attributes = file
            .root()
            .attrs()
            .map_err(|e| bad(format!("its attributes: {e}")))?
            .into_iter()
            .filter_map(|(name, value)| Some((name, value.as_str()?.to_string())))
            .collect();
        let mut entries = BTreeMap::new();
        let mut pending = vec![String::new()];
        while let Some(prefix) = pending.pop() {
            let group = if prefix.is_empty() {
                file.root()
            } else {
                file.group(&prefix).map_err(|e| bad(format!("{prefix}: {e}")))?
            };
            let join = |name: &str| if prefix.is_empty() { name.to_string() } else { format!("{prefix}/{name}") };
            let mut entry = Entry::new();
            for name in group.datasets().map_err(|e| bad(format!("{prefix}: {e}")))? {
                let path_in_file = join(&name);
                let dataset = file.dataset(&path_in_file).map_err(|e| bad(format!("{path_in_file}: {e}")))?;
                let datatype = dataset.datatype().map_err(|e| bad(format!("{path_in_file}: {e}")))?;
                let element = Element::of(&datatype)
                    .ok_or_else(|| bad(format!("{path_in_file}: an element type hloc's files do not use")))?;
                let shape: Vec<usize> = dataset
                    .shape()
                    .map_err(|e| bad(format!("{path_in_file}: {e}")))?
                    .iter()
                    .map(|&d| d as usize)
                    .collect();
                let bytes = dataset.read_raw().map_err(|e| bad(format!("{path_in_file}: {e}")))?;
                let expected = shape.iter().try_fold(element.size(), |acc, &d| acc.checked_mul(d));
                if expected != Some(bytes.len()) {
                    return Err(bad(format!("{path_in_file}: {} bytes for shape {shape:?}", bytes.len())));
                }
                entry.insert(name, Array { element, shape, bytes });
            }
            if !entry.is_empty() {
                entries.insert(prefix.clone(), entry);
            }
            pending.extend(group.groups().map_err(|e| bad(format!("{prefix}: {e}")))?.iter().map(|g| join(g)));
        }
        Ok(Self { entries, attributes })
    }

    /// What the file holds, as recorded or, in a file that records nothing (hloc's), as its
    /// entries show; `None` for an empty file.
    pub fn kind(&self, origin: &Path) -> Result<Option<Kind>> {
        if let Some(recorded) = self.attributes.get(KIND) {
            return Kind::ALL.into_iter().find(|k| k.name() == recorded).map(Some).ok_or_else(|| {
                Error::data(origin.display(), format!("records the unknown kind `{recorded}` ({KIND})"))
            });
        }
        let of = |entry: &Entry| Kind::ALL.into_iter().find(|k| entry.contains_key(k.dataset()));
        let mut kinds = self.entries.iter().map(|(name, entry)| (name, of(entry)));
        let Some((first, kind)) = kinds.next() else { return Ok(None) };
        match kinds.find(|(_, k)| *k != kind) {
            None => Ok(kind),
            Some((other, _)) => Err(Error::data(
                origin.display(),
                format!("`{first}` and `{other}` are entries of different kinds (keypoints, matches0 or neither)"),
            )),
        }
    }

    /// Refuses a file that holds another kind than `kind`; `what` names it on the command line.
    pub fn expect_kind(&self, kind: Kind, origin: &Path, what: &str) -> Result<()> {
        match self.kind(origin)? {
            Some(held) if held != kind => Err(Error::data(
                origin.display(),
                format!(
                    "{what}: holds {} (from {}), not {}; name a {} file",
                    held.name(),
                    held.command(),
                    kind.name(),
                    kind.name()
                ),
            )),
            _ => Ok(()),
        }
    }

    /// Records what the file holds.
    pub fn set_kind(&mut self, kind: Kind) {
        self.attributes.insert(KIND.into(), kind.name().into());
    }

    /// The settings that made the file, if it records them.
    pub fn settings(&self, origin: &Path) -> Result<Option<Settings>> {
        self.attributes
            .get(SETTINGS)
            .map(|json| {
                serde_json::from_str(json).map_err(|e| {
                    Error::data(origin.display(), format!("its {SETTINGS} is not a settings object ({e})"))
                })
            })
            .transpose()
    }

    pub fn set_settings(&mut self, settings: &Settings) {
        self.attributes.insert(SETTINGS.into(), serde_json::to_string(settings).expect("strings serialise"));
    }

    /// Refuses to put this file's entries (`origin`, named `what`) beside entries made with
    /// `settings` when they were made otherwise, naming each difference; `run` says where the
    /// other entries come from ("this run", another input's name).
    pub fn check_settings(&self, settings: Option<&Settings>, origin: &Path, what: &str, run: &str) -> Result<()> {
        let recorded = match (self.settings(origin)?, settings) {
            _ if self.entries.is_empty() => return Ok(()),
            (None, None) => return Ok(()),
            (None, Some(_)) => {
                return Err(Error::data(
                    origin.display(),
                    format!(
                        "{what}: its {} entries record no settings (not written by this version of man), \
                         unlike {run}; write elsewhere",
                        self.entries.len()
                    ),
                ))
            }
            (Some(recorded), _) => recorded,
        };
        let settings = settings.cloned().unwrap_or_default();
        let none = String::from("(none)");
        let differences: Vec<String> = recorded
            .keys()
            .chain(settings.keys())
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .filter(|key| recorded.get(*key) != settings.get(*key))
            .map(|key| {
                let (was, is) = (recorded.get(key).unwrap_or(&none), settings.get(key).unwrap_or(&none));
                format!("{key}: {was} there, {is} in {run}")
            })
            .collect();
        if differences.is_empty() {
            return Ok(());
        }
        Err(Error::data(
            origin.display(),
            format!(
                "{what}: its entries were made otherwise ({}); write elsewhere, or remove it to start afresh",
                differences.join("; ")
            ),
        ))
    }

    /// Writes every entry, in sorted order, to `path` atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        // The group tree: a node per path component, entries' datasets at their leaves.
        #[derive(Default)]
        struct Node<'a> {
            children: BTreeMap<&'a str, Node<'a>>,
            datasets: Option<&'a Entry>,
        }
        let mut root = Node::default();
        for (name, entry) in &self.entries {
            let mut node = &mut root;
            for part in name.split('/') {
                node = node.children.entry(part).or_default();
            }
            node.datasets = Some(entry);
        }
        fn build(group: &mut GroupBuilder, node: &Node) {
            for (name, array) in node.datasets.into_iter().flatten() {
                let shape: Vec<u64> = array.shape.iter().map(|&d| d as u64).collect();
                group
                    .create_dataset(name)
                    .with_raw_data(array.element.datatype(), array.bytes.clone(), array.len() as u64)
                    .with_shape(&shape);
            }
            for (name, child) in &node.children {
                let mut sub = group.create_group(name);
                build(&mut sub, child);
                group.add_group(sub.finish());
            }
        }
        let mut builder = hdf5_pure::FileBuilder::new();
        for (name, value) in &self.attributes {
            builder.set_attr(name, hdf5_pure::AttrValue::String(value.clone()));
        }
        for (name, child) in &root.children {
            let mut group = builder.create_group(name);
            build(&mut group, child);
            builder.add_group(group.finish());
        }
        let bytes = builder.finish().map_err(|e| Error::output(path.display(), format!("cannot encode HDF5 ({e})")))?;
        write_atomic(path, &bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entries_round_trip_with_nested_names_and_every_element_type() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.h5");
        let mut file = H5File::default();
        let entry = |scale: f32| -> Entry {
            [
                ("keypoints".to_string(), Array::f32(vec![2, 2], &[0.0, 1.5, 2.0 * scale, 3.0], false)),
                ("descriptors".to_string(), Array::f32(vec![1, 2], &[0.25, -1.0], true)),
                ("matches0".to_string(), Array::i16(&[-1, 1])),
                ("image_size".to_string(), Array::i64(&[640, 480])),
            ]
            .into()
        };
        file.entries.insert("a/b/c.jpg".into(), entry(1.0));
        file.entries.insert("a/d.jpg".into(), entry(2.0));
        file.entries.insert("e.png".into(), entry(3.0));
        file.save(&path).unwrap();
        let read = H5File::open(&path).unwrap();
        assert_eq!(read, file);
        assert_eq!(read.entries["a/d.jpg"]["keypoints"].to_f32().unwrap(), vec![0.0, 1.5, 4.0, 3.0]);
        assert_eq!(read.entries["a/d.jpg"]["descriptors"].to_f32().unwrap(), vec![0.25, -1.0]);
        assert_eq!(read.entries["e.png"]["matches0"].to_i64().unwrap(), vec![-1, 1]);
        // The same entries give the same bytes.
        let again = dir.path().join("g.h5");
        read.save(&again).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), std::fs::read(&again).unwrap());
        std::fs::write(&path, b"not hdf5").unwrap();
        assert!(H5File::open(&path).unwrap_err().to_string().contains("not a readable HDF5 file"));
        let e = H5File::open(dir.path()).unwrap_err().to_string();
        assert!(e.contains("is a folder, not an HDF5 file"), "{e}");
    }

    #[test]
    fn files_record_their_kind_and_settings_and_refuse_other_ones() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.h5");
        let features: Entry = [("keypoints".to_string(), Array::f32(vec![1, 2], &[1.0, 2.0], false))].into();
        let matches: Entry = [("matches0".to_string(), Array::i16(&[-1]))].into();
        let mut file = H5File::default();
        file.entries.insert("a.png".into(), features.clone());
        // A file without attributes (hloc's) is known by its entries.
        assert_eq!(file.kind(&path).unwrap(), Some(Kind::Features));
        let settings = Settings::from([("keypoints".to_string(), "harris".to_string())]);
        file.set_kind(Kind::Features);
        file.set_settings(&settings);
        file.save(&path).unwrap();
        let read = H5File::open(&path).unwrap();
        assert_eq!(read, file);
        assert_eq!(read.settings(&path).unwrap(), Some(settings.clone()));
        let e = read.expect_kind(Kind::Matches, &path, "-o").unwrap_err().to_string();
        assert!(e.contains("f.h5: -o: holds features (from man extract), not matches"), "{e}");
        read.check_settings(Some(&settings), &path, "-o", "this run").unwrap();
        let other = Settings::from([("keypoints".to_string(), "fast".to_string())]);
        let e = read.check_settings(Some(&other), &path, "-o", "this run").unwrap_err().to_string();
        assert!(e.contains("keypoints: harris there, fast in this run"), "{e}");
        // Entries that record nothing are not completed with entries made some way.
        let e = H5File { entries: read.entries.clone(), ..H5File::default() }
            .check_settings(Some(&settings), &path, "-o", "this run")
            .unwrap_err()
            .to_string();
        assert!(e.contains("record no settings"), "{e}");
        file.entries.insert("b.png/a.png".into(), matches);
        file.attributes.clear();
        let e = file.kind(&path).unwrap_err().to_string();
        assert!(e.contains("different kinds"), "{e}");
    }
}
