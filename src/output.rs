//! Writing outputs: every file the library writes goes through `write_atomic`, so a crash or
//! a failed encode never leaves a half-written file in place of a good one.

use std::fs::{File, TryLockError};
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// The folder of a file path (`.` for a bare name) and its file name.
fn folder_and_name(path: &Path) -> Result<(&Path, String)> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().ok_or_else(|| Error::output(path.display(), "not a file path"))?;
    Ok((dir, name.to_string_lossy().into_owned()))
}

/// The temporary sibling this process writes `path` through, `.NAME.tmpPID`: what
/// `OutputLock::take` removes when a killed writer left one.
pub fn temporary(path: &Path) -> Result<PathBuf> {
    let (dir, name) = folder_and_name(path)?;
    Ok(dir.join(format!(".{name}.tmp{}", std::process::id())))
}

/// Writes a file atomically: to a temporary sibling first, then renamed over the target.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = temporary(path)?;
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
        // Writing to a FIFO blocks until a reader comes, reading a device never ends: only a
        // regular file, or nothing yet, is an output.
        match std::fs::metadata(out) {
            Ok(meta) if meta.is_dir() => {
                return Err(Error::output(out.display(), format!("{what}: is a folder, not a file")))
            }
            Ok(meta) if !meta.is_file() => {
                return Err(Error::output(
                    out.display(),
                    format!("{what}: is {}, not a regular file; name a file", special_kind(&meta)),
                ))
            }
            _ => {}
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

/// What a file that is neither a regular file nor a folder is, in words.
#[cfg(unix)]
pub fn special_kind(meta: &std::fs::Metadata) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    let kind = meta.file_type();
    match () {
        _ if kind.is_fifo() => "a FIFO",
        _ if kind.is_char_device() || kind.is_block_device() => "a device",
        _ if kind.is_socket() => "a socket",
        _ => "a special file",
    }
}

#[cfg(not(unix))]
pub fn special_kind(_: &std::fs::Metadata) -> &'static str {
    "a special file"
}

/// The one writer of an output: an advisory lock on `.NAME.lock` beside it, held until it is
/// dropped, so that two jobs never write one file (each would replace the other's results).
/// Taking it also removes the temporaries a killed writer of the output left, which no other
/// writer can be using while the lock is held.
#[derive(Debug)]
pub struct OutputLock {
    path: PathBuf,
    // Holds the lock while open.
    _file: File,
}

impl OutputLock {
    /// Locks `out` (named `what` on the command line) for this process, or refuses when
    /// another job holds it.
    pub fn take(out: &Path, what: &str) -> Result<Self> {
        let (dir, name) = folder_and_name(out)?;
        let path = dir.join(format!(".{name}.lock"));
        loop {
            let file = File::options()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&path)
                .map_err(|e| Error::io(&path, e))?;
            match file.try_lock() {
                Ok(()) => {}
                Err(TryLockError::WouldBlock) => {
                    let holder = std::fs::read_to_string(&path).unwrap_or_default();
                    let holder = holder.trim();
                    let by = if holder.is_empty() { String::new() } else { format!(" (process {holder})") };
                    return Err(Error::output(
                        out.display(),
                        format!(
                            "{what}: another job is writing it{by}, holding {}; wait for it to finish, or give \
                             each job an output of its own (one per --shard, then `man merge`)",
                            path.display()
                        ),
                    ));
                }
                Err(TryLockError::Error(e)) => return Err(Error::io(&path, e)),
            }
            // A writer that is done removes the lock file while it still holds the lock: a lock
            // taken on a file no longer at `path` guards nothing, so it is taken anew.
            if same_file(&file, &path) {
                use std::io::Write;
                file.set_len(0)
                    .and_then(|()| write!(&file, "{}", std::process::id()))
                    .map_err(|e| Error::io(&path, e))?;
                remove_temporaries(dir, &name).map_err(|e| Error::io(dir, e))?;
                return Ok(Self { path, _file: file });
            }
        }
    }
}

impl Drop for OutputLock {
    fn drop(&mut self) {
        // Removed before the file closes, so no job can lock it after it is gone.
        let _ = std::fs::remove_file(&self.path);
    }
}

#[cfg(unix)]
fn same_file(file: &File, path: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (file.metadata(), std::fs::metadata(path)) {
        (Ok(a), Ok(b)) => (a.dev(), a.ino()) == (b.dev(), b.ino()),
        _ => false,
    }
}

#[cfg(not(unix))]
fn same_file(_: &File, path: &Path) -> bool {
    // An open file cannot be removed there, so the lock file is still the one opened.
    path.exists()
}

/// Removes `.NAME.tmpPID` files of `name` in `dir`, left by writers killed before their rename
/// (and the `-journal` SQLite keeps beside a database being written).
fn remove_temporaries(dir: &Path, name: &str) -> std::io::Result<()> {
    let prefix = format!(".{name}.tmp");
    for entry in std::fs::read_dir(dir)? {
        let file = entry?.file_name();
        let stale = file
            .to_str()
            .and_then(|f| f.strip_prefix(&prefix))
            .map(|rest| rest.strip_suffix("-journal").unwrap_or(rest))
            .is_some_and(|pid| !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()));
        if stale {
            std::fs::remove_file(dir.join(&file))?;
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
    fn one_writer_holds_an_output_and_the_next_clears_a_killed_writers_temporaries() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out.h5");
        std::fs::write(&out, b"old").unwrap();
        // What a writer killed before its rename leaves: its temporary and its lock file.
        let (stale, lock_file) = (dir.path().join(".out.h5.tmp12345"), dir.path().join(".out.h5.lock"));
        std::fs::write(&stale, b"half").unwrap();
        std::fs::write(&lock_file, b"12345").unwrap();
        let journal = dir.path().join(".out.h5.tmp12345-journal");
        std::fs::write(&journal, b"sqlite").unwrap();
        let other = dir.path().join(".other.h5.tmp12345");
        std::fs::write(&other, b"not ours").unwrap();
        let lock = OutputLock::take(&out, "-o").unwrap();
        assert!(!stale.exists() && !journal.exists(), "a killed writer's temporary survived");
        assert!(other.exists(), "another output's temporary was removed");
        let e = OutputLock::take(&out, "-o").unwrap_err().to_string();
        assert!(e.contains("out.h5") && e.contains("another job is writing it") && e.contains("process"), "{e}");
        drop(lock);
        let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(left.len(), 2, "the lock file stayed: {left:?}");
        assert_eq!(std::fs::read(&out).unwrap(), b"old");
        drop(OutputLock::take(&out, "-o").unwrap());
    }

    #[cfg(unix)]
    #[test]
    fn only_a_regular_file_or_nothing_is_an_output() {
        let dir = tempfile::tempdir().unwrap();
        let link = dir.path().join("zero.h5");
        std::os::unix::fs::symlink("/dev/zero", &link).unwrap();
        let e = check_outputs(&[], &[("-o", &link)]).unwrap_err().to_string();
        assert!(e.contains("zero.h5") && e.contains("a device, not a regular file"), "{e}");
        let fifo = dir.path().join("fifo");
        assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
        let e = check_outputs(&[], &[("-o", &fifo)]).unwrap_err().to_string();
        assert!(e.contains("a FIFO"), "{e}");
        let file = dir.path().join("real.h5");
        std::fs::write(&file, b"x").unwrap();
        let to_file = dir.path().join("link.h5");
        std::os::unix::fs::symlink(&file, &to_file).unwrap();
        check_outputs(&[], &[("-o", &to_file), ("--viz", &dir.path().join("new.png"))]).unwrap();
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
