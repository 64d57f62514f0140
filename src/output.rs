//! Writing outputs: every file the library writes goes through `write_atomic`, so a crash or
//! a failed encode never leaves a half-written file in place of a good one.

use std::path::Path;

use crate::error::{Error, Result};

/// Writes a file atomically: to a temporary sibling first, then renamed over the target.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().ok_or_else(|| Error::output(path.display(), "not a file path"))?;
    let tmp = dir.join(format!(".{}.tmp{}", name.to_string_lossy(), std::process::id()));
    // On any failure (a full disk mid-write, a rename across devices) the half-written
    // temporary goes, and the error names the output, not the temporary.
    std::fs::write(&tmp, bytes).and_then(|()| std::fs::rename(&tmp, path)).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}

/// Checks, before any work, that every output can be written and destroys nothing: no output
/// is one of the inputs (or the same file under another name), no two outputs are the same
/// file, and each output's folder exists. `what` names each output (e.g. `-o`, `--viz`).
pub fn check_outputs(inputs: &[&Path], outputs: &[(&str, &Path)]) -> Result<()> {
    let identity = |p: &Path| std::fs::canonicalize(p).ok();
    // An output that does not exist yet may still be an input by another name: compare the
    // canonical folder and the file name.
    let resolved = |p: &Path| {
        let dir = p.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
        identity(p).or_else(|| Some(identity(dir)?.join(p.file_name()?)))
    };
    for (k, &(what, out)) in outputs.iter().enumerate() {
        if out.is_dir() {
            return Err(Error::output(out.display(), format!("{what}: is a folder, not a file")));
        }
        let dir = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        if !dir.is_dir() {
            return Err(Error::output(out.display(), format!("{what}: its folder {} does not exist", dir.display())));
        }
        let target = resolved(out);
        for input in inputs {
            if target.is_some() && identity(input) == target {
                return Err(Error::output(
                    out.display(),
                    format!("{what}: is also an input ({}); writing it would destroy it", input.display()),
                ));
            }
        }
        for &(other_what, other) in &outputs[..k] {
            if target.is_some() && target == resolved(other) {
                return Err(Error::output(out.display(), format!("{what} and {other_what} name the same file")));
            }
        }
    }
    Ok(())
}

/// The lower-case extension of a path, if any.
pub fn extension(path: &Path) -> Option<String> {
    path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outputs_that_would_destroy_inputs_or_each_other_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let input = dir.path().join("a.png");
        std::fs::write(&input, b"image").unwrap();
        let e = check_outputs(&[&input], &[("-o", &input)]).unwrap_err().to_string();
        assert!(e.contains("is also an input"), "{e}");
        // The same file by another spelling.
        let other_spelling = dir.path().join(".").join("a.png");
        assert!(check_outputs(&[&input], &[("--viz", &other_spelling)]).is_err());
        let out = dir.path().join("same.png");
        let e = check_outputs(&[&input], &[("-o", &out), ("--viz", &out)]).unwrap_err().to_string();
        assert!(e.contains("-o and --viz name the same file") || e.contains("--viz and -o"), "{e}");
        let e = check_outputs(&[], &[("--viz", dir.path())]).unwrap_err().to_string();
        assert!(e.contains("is a folder"), "{e}");
        let missing = dir.path().join("no/such/out.json");
        let e = check_outputs(&[], &[("-o", &missing)]).unwrap_err().to_string();
        assert!(e.contains("does not exist"), "{e}");
        assert!(check_outputs(&[&input], &[("-o", &dir.path().join("m.json")), ("--viz", &out)]).is_ok());
        // Nothing was written or removed.
        assert_eq!(std::fs::read(&input).unwrap(), b"image");
    }

    #[test]
    fn a_failed_write_leaves_no_temporary_behind() {
        let dir = tempfile::tempdir().unwrap();
        // Renaming onto a folder that holds a file fails after the temporary was written.
        let target = dir.path().join("taken");
        std::fs::create_dir(&target).unwrap();
        std::fs::write(target.join("inside"), b"x").unwrap();
        let e = write_atomic(&target, b"new").unwrap_err().to_string();
        assert!(e.contains("taken"), "{e}");
        let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(left, vec![std::ffi::OsString::from("taken")]);
        assert_eq!(std::fs::read(target.join("inside")).unwrap(), b"x");
    }
}
