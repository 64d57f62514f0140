//! Pair lists in hloc's format (`name0 name1` per line) from an image list: every pair, or
//! the neighbours of each image in a sequence plus sparse loop-closure candidates.

use std::collections::HashSet;
use std::path::{Component, Path, PathBuf};

use crate::error::{Error, Result};

/// Image names, one per line (blank lines and `#` comments skipped), as in hloc's lists.
pub fn read_image_list(path: &Path) -> Result<Vec<String>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let names: Vec<String> =
        text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#')).map(String::from).collect();
    check_names(names, path)
}

/// Every image file below `dir`, by its path relative to `dir` with `/` separators, sorted.
/// Links are followed, each real folder and file once: a folder reached again (a link loop,
/// or a second link to it) is not walked again, and a file reached under several names is
/// listed under the first in sorted order.
pub fn list_images(dir: &Path) -> Result<Vec<String>> {
    let canonical = |path: &Path| std::fs::canonicalize(path).map_err(|e| Error::io(path, e));
    let mut found: Vec<(String, PathBuf)> = Vec::new();
    let mut walked = HashSet::from([canonical(dir)?]);
    let mut folders = vec![PathBuf::new()];
    while let Some(relative) = folders.pop() {
        let folder = dir.join(&relative);
        let mut entries = std::fs::read_dir(&folder)
            .and_then(|entries| entries.map(|e| e.map(|e| e.file_name())).collect::<std::io::Result<Vec<_>>>())
            .map_err(|e| Error::io(&folder, e))?;
        // In sorted order, so that the name a folder reached twice is walked under never
        // depends on the order the system lists a folder in.
        entries.sort();
        for file_name in entries {
            let (name, path) = (relative.join(&file_name), folder.join(&file_name));
            if path.is_dir() {
                if walked.insert(canonical(&path)?) {
                    folders.push(name);
                }
            } else if is_image(&name) && path.is_file() {
                found.push((name.to_string_lossy().replace('\\', "/"), canonical(&path)?));
            }
        }
    }
    found.sort();
    let mut listed = HashSet::new();
    let names = found.into_iter().filter(|(_, real)| listed.insert(real.clone())).map(|(name, _)| name).collect();
    check_names(names, dir)
}

fn is_image(path: &Path) -> bool {
    let ext = crate::output::extension(path).unwrap_or_default();
    matches!(ext.as_str(), "png" | "jpg" | "jpeg" | "ppm" | "pgm" | "bmp" | "tif" | "tiff" | "webp")
}

fn check_names(names: Vec<String>, origin: &Path) -> Result<Vec<String>> {
    if names.is_empty() {
        return Err(Error::data(origin.display(), "no images in the list"));
    }
    if let Some(bad) = names.iter().find(|n| n.contains(char::is_whitespace)) {
        return Err(Error::data(
            origin.display(),
            format!("`{bad}`: hloc's pairs format has no room for spaces in names"),
        ));
    }
    names.iter().try_for_each(|name| check_relative(name, origin))?;
    let mut sorted = names.clone();
    sorted.sort();
    if let Some(w) = sorted.windows(2).find(|w| w[0] == w[1]) {
        return Err(Error::data(origin.display(), format!("`{}` is listed twice", w[0])));
    }
    Ok(names)
}

/// An image name must stay inside the images folder it is relative to (and be a group path of
/// the HDF5 files): no absolute path, no `..`, no empty or `.` component.
fn check_relative(name: &str, origin: &Path) -> Result<()> {
    let inside = !name.is_empty()
        && !name.starts_with('/')
        && name.split('/').all(|part| !part.is_empty() && part != ".")
        && Path::new(name).components().all(|c| matches!(c, Component::Normal(_)));
    if inside {
        return Ok(());
    }
    Err(Error::data(
        origin.display(),
        format!(
            "`{name}`: image names are relative to the images folder and stay inside it (no absolute path, no `..`)"
        ),
    ))
}

/// Every unordered pair once, (i, j) with i < j in list order.
pub fn exhaustive(names: &[String]) -> Vec<(String, String)> {
    let mut pairs = Vec::new();
    for (i, a) in names.iter().enumerate() {
        for b in &names[i + 1..] {
            pairs.push((a.clone(), b.clone()));
        }
    }
    pairs
}

/// Each image with the next `window` images, and, with `loop_closure` = N > 0, with every
/// N-th image after the window too (i + window + N, i + window + 2N, …): sparse candidates
/// for closing loops, without the quadratic cost of all pairs.
pub fn sequential(names: &[String], window: usize, loop_closure: usize) -> Result<Vec<(String, String)>> {
    if window == 0 {
        return Err(Error::Argument("window: each image needs at least one neighbour (1 or more)".into()));
    }
    let mut pairs = Vec::new();
    for i in 0..names.len() {
        let mut partners: Vec<usize> = (i + 1..names.len().min(i + window + 1)).collect();
        if loop_closure > 0 {
            partners.extend((i + window + loop_closure..names.len()).step_by(loop_closure));
        }
        pairs.extend(partners.into_iter().map(|j| (names[i].clone(), names[j].clone())));
    }
    Ok(pairs)
}

/// Reads hloc's pairs file: `name0 name1` per line (blank lines and `#` comments skipped).
/// A pair listed again, in either order, is matched once, at its first line: hloc's
/// retrieval lists both orders of two images that retrieve each other, and hloc matches them
/// once too.
pub fn read_pairs(path: &Path) -> Result<Vec<(String, String)>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut pairs = Vec::new();
    let mut seen = HashSet::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        match line.split_whitespace().collect::<Vec<_>>()[..] {
            [a, b] if a != b => {
                check_relative(a, path)?;
                check_relative(b, path)?;
                let unordered = if a < b { (a, b) } else { (b, a) };
                if seen.insert(unordered) {
                    pairs.push((a.to_string(), b.to_string()));
                }
            }
            [_, _] => return Err(Error::data(path.display(), format!("line {}: an image paired with itself", i + 1))),
            _ => return Err(Error::data(path.display(), format!("line {}: expected `name0 name1`", i + 1))),
        }
    }
    if pairs.is_empty() {
        return Err(Error::data(path.display(), "no pairs in the file"));
    }
    Ok(pairs)
}

/// Every image a pairs list names, once each, sorted.
pub fn images_of(pairs: &[(String, String)]) -> Vec<&str> {
    let mut names: Vec<&str> = pairs.iter().flat_map(|(a, b)| [a.as_str(), b.as_str()]).collect();
    names.sort();
    names.dedup();
    names
}

/// Writes pairs as `name0 name1` lines, atomically.
pub fn write_pairs(path: &Path, pairs: &[(String, String)]) -> Result<()> {
    let text: String = pairs.iter().map(|(a, b)| format!("{a} {b}\n")).collect();
    crate::output::write_atomic(path, text.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(n: usize) -> Vec<String> {
        (0..n).map(|i| format!("seq/{i:03}.jpg")).collect()
    }

    #[test]
    fn exhaustive_pairs_are_all_unordered_pairs_once() {
        let pairs = exhaustive(&names(5));
        assert_eq!(pairs.len(), 10);
        assert_eq!(pairs[0], ("seq/000.jpg".into(), "seq/001.jpg".into()));
        assert!(pairs.iter().all(|(a, b)| a < b));
    }

    #[test]
    fn sequential_pairs_are_the_window_and_the_loop_candidates() {
        let n = names(10);
        let pairs = sequential(&n, 2, 0).unwrap();
        assert_eq!(pairs.len(), 9 + 8);
        let with_loops = sequential(&n, 2, 3).unwrap();
        // Image 0: 1, 2 (window), then 5, 8 (2 + 3, 2 + 6).
        let of0: Vec<&str> = with_loops.iter().filter(|(a, _)| a == "seq/000.jpg").map(|(_, b)| b.as_str()).collect();
        assert_eq!(of0, ["seq/001.jpg", "seq/002.jpg", "seq/005.jpg", "seq/008.jpg"]);
        assert!(sequential(&n, 0, 0).is_err());
    }

    #[test]
    fn lists_are_checked_and_folders_listed_recursively() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("a/b")).unwrap();
        for name in ["x.png", "a/y.jpg", "a/b/z.JPG", "notes.txt"] {
            std::fs::write(dir.path().join(name), b"").unwrap();
        }
        assert_eq!(list_images(dir.path()).unwrap(), ["a/b/z.JPG", "a/y.jpg", "x.png"]);
        let list = dir.path().join("list.txt");
        std::fs::write(&list, "# images\nx.png\n\na/y.jpg\nx.png\n").unwrap();
        assert!(read_image_list(&list).unwrap_err().to_string().contains("`x.png` is listed twice"));
        std::fs::write(&list, "my photo.png\n").unwrap();
        assert!(read_image_list(&list).unwrap_err().to_string().contains("spaces"));
        let pairs = dir.path().join("pairs.txt");
        write_pairs(&pairs, &exhaustive(&names(3))).unwrap();
        assert_eq!(read_pairs(&pairs).unwrap(), exhaustive(&names(3)));
        std::fs::write(&pairs, "a.jpg b.jpg c.jpg\n").unwrap();
        assert!(read_pairs(&pairs).unwrap_err().to_string().contains("line 1"));
        // A pair again, in either order, is matched once, at its first line.
        std::fs::write(&pairs, "a.jpg b.jpg\nb.jpg c.jpg\na.jpg b.jpg\nb.jpg a.jpg\n").unwrap();
        let once = [("a.jpg".to_string(), "b.jpg".to_string()), ("b.jpg".into(), "c.jpg".into())];
        assert_eq!(read_pairs(&pairs).unwrap(), once);
        // Names that leave the images folder are refused by name, in lists and pairs alike.
        for name in ["/etc/passwd.png", "../up.png", "a/../../up.png", "a//b.png", "./x.png"] {
            std::fs::write(&list, format!("x.png\n{name}\n")).unwrap();
            let e = read_image_list(&list).unwrap_err().to_string();
            assert!(e.contains("list.txt") && e.contains(&format!("`{name}`")) && e.contains("stay inside"), "{e}");
            std::fs::write(&pairs, format!("x.png {name}\n")).unwrap();
            let e = read_pairs(&pairs).unwrap_err().to_string();
            assert!(e.contains(&format!("`{name}`")) && e.contains("stay inside"), "{e}");
        }
    }

    #[cfg(unix)]
    #[test]
    fn links_are_followed_once_per_real_folder_and_file() {
        use std::os::unix::fs::symlink;
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("a")).unwrap();
        for name in ["x.png", "a/y.png"] {
            std::fs::write(dir.path().join(name), b"").unwrap();
        }
        // A loop to the folder itself, one to a parent, a second name of a folder and of a file.
        symlink(".", dir.path().join("self")).unwrap();
        symlink("..", dir.path().join("a/up")).unwrap();
        symlink("a", dir.path().join("b")).unwrap();
        symlink("x.png", dir.path().join("z.png")).unwrap();
        assert_eq!(list_images(dir.path()).unwrap(), ["a/y.png", "x.png"]);
    }
}
