//! Keypoints from any detector, as files: JSON (`[[x, y], …]` or `{"keypoints": [[x, y], …]}`),
//! CSV (x, y per row, optional header) or `.npy` (float [K, 2]). Coordinates are pixels of the
//! original image, (0, 0) the centre of the top-left pixel.

use std::path::Path;

use ndarray::Array2;
use ndarray_npy::{ReadNpyError, ReadNpyExt};

use crate::error::{Error, Result};

/// Reads a keypoint file and checks every coordinate against the image size (W, H).
pub fn read_keypoints(path: &Path, image_size: (usize, usize)) -> Result<Vec<[f32; 2]>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let name = path.display();
    if bytes.is_empty() {
        return Err(Error::keypoints(&name, "empty keypoint file"));
    }
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    // The content decides (a JSON file named .txt is still JSON); the extension only has to
    // be one of ours.
    if !matches!(ext.as_str(), "json" | "csv" | "txt" | "npy") {
        return Err(Error::keypoints(name, format!("unknown keypoint format `.{ext}` (use .json, .csv or .npy)")));
    }
    let first = bytes.iter().find(|b| !b.is_ascii_whitespace()).copied();
    let points = if bytes.starts_with(b"\x93NUMPY") {
        parse_npy(&bytes)
    } else if matches!(first, Some(b'[' | b'{')) {
        parse_json(&bytes)
    } else if ext == "npy" {
        Err("not an .npy file (no \\x93NUMPY magic)".to_string())
    } else {
        parse_csv(&bytes)
    }
    .map_err(|e| Error::keypoints(&name, e))?;
    check_inside(&points, image_size).map_err(|e| Error::keypoints(&name, e))?;
    Ok(points)
}

/// Every keypoint must be finite and inside the image: 0 ≤ x < W, 0 ≤ y < H. Keypoints are
/// numbered from 1, as the rows of the file that holds them.
pub fn check_inside(points: &[[f32; 2]], size: (usize, usize)) -> Result<(), String> {
    check_within(points, size, 0.0)
}

/// The same, with `margin` pixels beyond each edge allowed: −margin ≤ x < W + margin.
pub fn check_within(points: &[[f32; 2]], (w, h): (usize, usize), margin: f32) -> Result<(), String> {
    for (i, &[x, y]) in (1..).zip(points) {
        if !(x.is_finite() && y.is_finite()) {
            return Err(format!("keypoint {i} has a non-finite coordinate ({x}, {y})"));
        }
        if x < -margin || y < -margin || x >= w as f32 + margin || y >= h as f32 + margin {
            return Err(format!("keypoint {i} at ({x}, {y}) is outside the {w}x{h} image"));
        }
    }
    Ok(())
}

fn rows_to_points(rows: Vec<Vec<f64>>) -> Result<Vec<[f32; 2]>, String> {
    rows.into_iter()
        .enumerate()
        .map(|(i, row)| match row.as_slice() {
            [x, y] => Ok([*x as f32, *y as f32]),
            [_] => Err(format!("row {} has 1 value, expected 2 (x, y)", i + 1)),
            _ => Err(format!("row {} has {} values, expected 2 (x, y)", i + 1, row.len())),
        })
        .collect()
}

fn parse_json(bytes: &[u8]) -> Result<Vec<[f32; 2]>, String> {
    let value: serde_json::Value = serde_json::from_slice(bytes).map_err(|e| format!("invalid JSON ({e})"))?;
    let list = match &value {
        serde_json::Value::Object(map) => map.get("keypoints").ok_or("a JSON object needs a `keypoints` field")?,
        other => other,
    };
    let rows: Vec<Vec<serde_json::Value>> =
        serde_json::from_value(list.clone()).map_err(|_| "keypoints must be a list of [x, y] rows".to_string())?;
    let rows = rows
        .into_iter()
        .enumerate()
        .map(|(i, row)| {
            row.iter()
                .map(|v| v.as_f64().ok_or_else(|| format!("row {}: `{v}` is not a number", i + 1)))
                .collect::<Result<Vec<f64>, String>>()
        })
        .collect::<Result<_, _>>()?;
    rows_to_points(rows)
}

fn parse_csv(bytes: &[u8]) -> Result<Vec<[f32; 2]>, String> {
    let text = std::str::from_utf8(bytes).map_err(|_| "not UTF-8 text".to_string())?;
    let mut rows = Vec::new();
    for (line_no, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line.split([',', ';', ' ', '\t']).filter(|f| !f.is_empty()).collect();
        let parsed: Result<Vec<f64>, _> = fields.iter().map(|f| f.parse::<f64>()).collect();
        // A header is a first line with no number in it (`x,y`); a line with a typo in a
        // number (`1O,10`) is an error, never a header.
        let is_header = rows.is_empty() && line_no == 0 && fields.iter().all(|f| f.parse::<f64>().is_err());
        match parsed {
            Ok(values) => rows.push(values),
            Err(_) if is_header => continue,
            Err(_) => return Err(format!("line {}: `{line}` is not numbers", line_no + 1)),
        }
    }
    rows_to_points(rows)
}

fn parse_npy(bytes: &[u8]) -> Result<Vec<[f32; 2]>, String> {
    check_npy_size(bytes)?;
    let array = match Array2::<f32>::read_npy(bytes) {
        Err(ReadNpyError::WrongDescriptor(_)) => Array2::<f64>::read_npy(bytes).map(|a| a.mapv(|v| v as f32)),
        read => read,
    }
    .map_err(npy_problem)?;
    rows_to_points(array.outer_iter().map(|row| row.iter().map(|&v| v as f64).collect()).collect())
}

/// Refuses an `.npy` whose header's shape needs more data than the file holds. Written here
/// because ndarray-npy allocates the header's shape before it reads the data, so a 145-byte
/// file claiming (10¹², 2) would abort the process.
fn check_npy_size(bytes: &[u8]) -> Result<(), String> {
    let (length_bytes, start) = match bytes.get(6) {
        Some(1) => (2, 10usize),
        Some(2 | 3) => (4, 12),
        _ => return Ok(()), // ndarray-npy names the bad version
    };
    let Some(length) = bytes.get(8..8 + length_bytes) else { return Ok(()) };
    let length = length.iter().rev().fold(0usize, |acc, &b| acc << 8 | b as usize);
    let Some(header) = bytes.get(start..start.saturating_add(length)).and_then(|h| std::str::from_utf8(h).ok()) else {
        return Ok(());
    };
    let Some(shape) = header.split("'shape':").nth(1).and_then(|s| s.split(')').next()) else { return Ok(()) };
    let elements = shape
        .trim_start_matches([' ', '('])
        .split(',')
        .map(str::trim)
        .filter(|d| !d.is_empty())
        .try_fold(1u128, |acc, d| d.parse::<u128>().ok().and_then(|d| acc.checked_mul(d)));
    // The element size is the dtype's; a dtype keypoints cannot have is named as such, not
    // taken for a short file.
    let item = match header.split("'descr':").nth(1).and_then(|d| d.split('\'').nth(1)) {
        Some(descr) if descr.ends_with("f8") => 8,
        Some(descr) if descr.ends_with("f4") => 4,
        Some(descr) => return Err(format!("dtype '{descr}': keypoints are float32 or float64")),
        None => return Ok(()),
    };
    let data = (bytes.len() - (start + length)) as u128;
    match elements.and_then(|e| e.checked_mul(item)) {
        Some(needed) if needed <= data => Ok(()),
        _ => Err(format!(
            "truncated: its header's shape ({}) needs more data than the {data} bytes it holds",
            shape.trim_start_matches([' ', '('])
        )),
    }
}

/// What is wrong with an `.npy` file, in the terms of a keypoint array.
fn npy_problem(error: ReadNpyError) -> String {
    match error {
        ReadNpyError::WrongNdim(_, 0) => "a scalar, not a [K, 2] array of keypoints".into(),
        ReadNpyError::WrongNdim(_, ndim) => format!("a {ndim}-D array, not a 2-D [K, 2] array of keypoints"),
        ReadNpyError::WrongDescriptor(descr) => format!("dtype {descr}: keypoints are float32 or float64"),
        ReadNpyError::MissingData => "truncated: it holds less data than its header's shape needs".into(),
        ReadNpyError::LengthOverflow => "its header's shape is impossibly large".into(),
        ReadNpyError::ExtraBytes(n) => format!("{n} bytes after the array's data (a damaged file?)"),
        other => format!("not a valid .npy file ({other})"),
    }
}

#[cfg(test)]
mod tests {
    use ndarray_npy::WriteNpyExt;

    use super::*;

    fn read(name: &str, content: &[u8]) -> Result<Vec<[f32; 2]>> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(name);
        std::fs::write(&path, content).unwrap();
        read_keypoints(&path, (100, 50))
    }

    #[test]
    fn reads_every_format() {
        let expected = vec![[1.5, 2.0], [99.0, 49.5]];
        assert_eq!(read("k.json", b"[[1.5, 2], [99, 49.5]]").unwrap(), expected);
        assert_eq!(read("k.json", br#"{"keypoints": [[1.5, 2], [99, 49.5]]}"#).unwrap(), expected);
        assert_eq!(read("k.csv", b"x,y\n1.5,2\n99,49.5\n").unwrap(), expected);
        let mut npy = Vec::new();
        ndarray_npy::WriteNpyExt::write_npy(&ndarray::arr2(&[[1.5f64, 2.0], [99.0, 49.5]]), &mut npy).unwrap();
        assert_eq!(read("k.npy", &npy).unwrap(), expected);
        assert_eq!(read("k.json", b"[]").unwrap(), Vec::<[f32; 2]>::new());
    }

    #[test]
    fn bad_files_are_named() {
        let err = |name, content: &[u8]| read(name, content).unwrap_err().to_string();
        assert!(err("k.json", b"").contains("empty keypoint file"));
        assert!(err("k.csv", b"1,2,3\n").contains("row 1 has 3 values"));
        assert!(err("k.csv", b"1,2\n7\n").contains("row 2 has 1 value,"));
        // A typo in the first row is an error, not a header, and JSON is JSON by content.
        assert!(err("k.csv", b"1O,10\n5,5\n").contains("line 1"));
        assert!(err("k.csv", b"1O,10\n").contains("line 1"));
        assert_eq!(read("k.txt", b" [[1, 2]]").unwrap(), vec![[1.0, 2.0]]);
        assert!(err("k.npy", b"1,2").contains("not an .npy file"));
        assert!(err("k.csv", b"1,2\nfoo,bar\n").contains("line 2"));
        assert!(err("k.json", b"[[1, NaN]]").contains("invalid JSON"));
        assert!(err("k.csv", b"1,nan\n").contains("non-finite"));
        assert!(err("k.csv", b"-1,2\n").contains("outside the 100x50 image"));
        assert!(err("k.csv", b"3,50\n").contains("keypoint 1 at (3, 50)"));
        assert!(err("k.npy", b"\x93NUMPY garbage").contains("not a valid .npy file"));
        let npy = |array: &dyn Fn(&mut Vec<u8>)| {
            let mut bytes = Vec::new();
            array(&mut bytes);
            bytes
        };
        let good = npy(&|b| ndarray::arr2(&[[1f32, 2.0], [3.0, 4.0]]).write_npy(b).unwrap());
        assert!(err("k.npy", &good[..good.len() - 3]).contains("truncated"));
        assert!(err("k.npy", &[&good[..], &[0u8; 5]].concat()).contains("5 bytes after the array's data"));
        assert!(err("k.npy", &npy(&|b| ndarray::arr1(&[1f32, 2.0]).write_npy(b).unwrap())).contains("a 1-D array"));
        let cube = npy(&|b| ndarray::Array3::<f64>::zeros((2, 2, 2)).write_npy(b).unwrap());
        assert!(err("k.npy", &cube).contains("a 3-D array"));
        let scalar = npy(&|b| ndarray::arr0(1f32).write_npy(b).unwrap());
        assert!(err("k.npy", &scalar).contains("a scalar"));
        let ints = npy(&|b| ndarray::arr2(&[[1i32, 2]]).write_npy(b).unwrap());
        assert!(err("k.npy", &ints).contains("float32 or float64"));
        // Narrower elements than float32 are a dtype error, not a short file.
        let narrow = [
            ("u1", npy(&|b| ndarray::arr2(&[[1u8, 2], [3, 4]]).write_npy(b).unwrap())),
            ("b1", npy(&|b| ndarray::arr2(&[[true, false]]).write_npy(b).unwrap())),
            ("f2", {
                // float32's header with float16's descriptor and as many bytes as float16 takes.
                let at = good.windows(3).position(|w| w == b"<f4").unwrap();
                [&good[..at], b"<f2", &good[at + 3..good.len() - 8]].concat()
            }),
        ];
        for (dtype, file) in narrow {
            let e = err("k.npy", &file);
            assert!(e.contains("dtype") && e.contains(dtype) && !e.contains("truncated"), "{e}");
        }
        let huge =
            std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fuzz-corpus/keypoints/huge-shape.npy")).unwrap();
        assert!(err("k.npy", &huge).contains("shape (1000000000000, 2) needs more data than the 17 bytes"));
        assert!(err("k.xyz", b"1,2").contains("unknown keypoint format"));
    }
}
