//! Long runs over a collection: the items of one shard, those already in the output skipped,
//! the rest on several threads, each result added to the output file, which is saved
//! (atomically) every few results and at the end. An interruption loses at most the results
//! since the last save, and a rerun picks up from there.

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::Instant;

use super::h5::{Entry, H5File};
use crate::error::{Error, Result};

/// A deterministic share of a list for one machine: items whose index ≡ K − 1 (mod N).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    /// 1-based.
    pub index: usize,
    pub count: usize,
}

impl Shard {
    pub const WHOLE: Shard = Shard { index: 1, count: 1 };

    pub fn select<T: Clone>(&self, items: &[T]) -> Vec<T> {
        items.iter().skip(self.index - 1).step_by(self.count).cloned().collect()
    }
}

impl std::str::FromStr for Shard {
    type Err = Error;

    fn from_str(text: &str) -> Result<Self> {
        let bad = || Error::Argument(format!("`{text}` is not a shard K/N with 1 ≤ K ≤ N"));
        let (k, n) = text.split_once('/').ok_or_else(bad)?;
        let (index, count) =
            (k.trim().parse::<usize>().map_err(|_| bad())?, n.trim().parse::<usize>().map_err(|_| bad())?);
        if index == 0 || index > count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

/// How a run goes.
#[derive(Clone, Copy, Debug)]
pub struct RunOptions {
    /// Worker threads.
    pub jobs: usize,
    /// Save the output after this many new results.
    pub save_every: usize,
}

/// What a run did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RunSummary {
    pub done: usize,
    pub skipped: usize,
    pub seconds_per_item: Option<f64>,
}

/// Computes `work(item)` for every item whose key is not yet in `file`, adding the results
/// under their keys and saving `file` to `out` (when given) as it goes. The first error
/// stops the run after the results so far are saved.
pub fn run<T: Sync>(
    items: &[T],
    key: impl Fn(&T) -> String + Sync,
    work: impl Fn(&T) -> Result<Entry> + Sync,
    file: &mut H5File,
    out: Option<&Path>,
    options: RunOptions,
    what: &str,
) -> Result<RunSummary> {
    let pending: Vec<&T> = items.iter().filter(|item| !file.entries.contains_key(&key(item))).collect();
    let skipped = items.len() - pending.len();
    if skipped > 0 {
        eprintln!("{skipped} of {} {what} already in the output: skipped", items.len());
    }
    let bar = indicatif::ProgressBar::new(pending.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{what} {{bar:30}} {{pos}}/{{len}} ({{per_sec}}, eta {{eta}})"
        ))
        .expect("a valid template"),
    );
    let (next, stop) = (AtomicUsize::new(0), AtomicBool::new(false));
    let start = Instant::now();
    let mut since_save = 0;
    let mut failure = None;
    std::thread::scope(|scope| {
        let (sender, receiver) = mpsc::channel();
        for _ in 0..options.jobs.max(1).min(pending.len().max(1)) {
            let sender = sender.clone();
            let (pending, next, stop, key, work) = (&pending, &next, &stop, &key, &work);
            scope.spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    let Some(item) = pending.get(next.fetch_add(1, Ordering::Relaxed)) else { break };
                    if sender.send((key(item), work(item))).is_err() {
                        break;
                    }
                }
            });
        }
        drop(sender);
        for (name, result) in receiver {
            match result {
                Ok(entry) => {
                    file.entries.insert(name, entry);
                    bar.inc(1);
                    since_save += 1;
                    if since_save >= options.save_every {
                        if let Some(out) = out {
                            if let Err(e) = file.save(out) {
                                failure.get_or_insert(e);
                                stop.store(true, Ordering::Relaxed);
                            }
                        }
                        since_save = 0;
                    }
                }
                Err(e) => {
                    failure.get_or_insert(e);
                    stop.store(true, Ordering::Relaxed);
                }
            }
        }
    });
    bar.finish_and_clear();
    if let Some(out) = out {
        // A run that did nothing writes its (empty) output only when it succeeded.
        if since_save > 0 || (!out.exists() && failure.is_none()) {
            file.save(out)?;
        }
    }
    if let Some(e) = failure {
        return Err(e);
    }
    let done = pending.len();
    let seconds_per_item = (done > 0).then(|| start.elapsed().as_secs_f64() / done as f64);
    Ok(RunSummary { done, skipped, seconds_per_item })
}

/// Every entry of `inputs` in one file, with what the first records of their kind and
/// settings: the inputs must hold one kind, made the same way, and an entry in several inputs
/// must be the same in each.
pub fn merge(inputs: &[&Path]) -> Result<H5File> {
    let mut merged = H5File::default();
    for (k, input) in inputs.iter().enumerate() {
        if !input.exists() {
            return Err(Error::data(input.display(), "no such file"));
        }
        let file = H5File::open(input)?;
        let first = inputs[0];
        if k == 0 {
            merged.attributes = file.attributes.clone();
        } else {
            if let Some(kind) = merged.kind(first)? {
                file.expect_kind(kind, input, "merge")?;
            }
            file.check_settings(merged.settings(first)?.as_ref(), input, "merge", &first.display().to_string())?;
        }
        for (name, entry) in file.entries {
            match merged.entries.get(&name) {
                Some(existing) if *existing != entry => {
                    return Err(Error::data(
                        input.display(),
                        format!("`{name}` differs from the same entry in an earlier input"),
                    ))
                }
                _ => {
                    merged.entries.insert(name, entry);
                }
            }
        }
    }
    Ok(merged)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sfm::h5::Array;

    #[test]
    fn shards_split_a_list_exactly_once() {
        let items: Vec<usize> = (0..10).collect();
        let shards: Vec<Vec<usize>> = (1..=3).map(|k| Shard { index: k, count: 3 }.select(&items)).collect();
        assert_eq!(shards, vec![vec![0, 3, 6, 9], vec![1, 4, 7], vec![2, 5, 8]]);
        assert_eq!("2/3".parse::<Shard>().unwrap(), Shard { index: 2, count: 3 });
        for bad in ["0/3", "4/3", "3", "a/b"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }

    #[test]
    fn a_run_skips_what_is_done_saves_what_it_did_and_stops_at_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out.h5");
        let entry = |i: i64| -> Entry { [("v".to_string(), Array::i64(&[i]))].into() };
        let items: Vec<i64> = (0..7).collect();
        let options = RunOptions { jobs: 2, save_every: 2 };
        let mut file = H5File::default();
        let fail_at_5 = |i: &i64| if *i == 5 { Err(Error::Argument("five".into())) } else { Ok(entry(*i)) };
        let err = run(&items, |i| format!("k{i}"), fail_at_5, &mut file, Some(&out), options, "items").unwrap_err();
        assert!(err.to_string().contains("five"));
        let saved = H5File::open(&out).unwrap();
        assert!(!saved.entries.contains_key("k5"));
        let mut file = saved;
        let summary =
            run(&items, |i| format!("k{i}"), |i| Ok(entry(*i)), &mut file, Some(&out), options, "items").unwrap();
        assert_eq!(summary.done + summary.skipped, 7);
        assert!(summary.skipped >= 1 && summary.done >= 1);
        let all = H5File::open(&out).unwrap();
        assert_eq!(all.entries.len(), 7);
        assert_eq!(all.entries["k3"]["v"].to_i64().unwrap(), vec![3]);
        // Merging two shards of the whole gives the whole; a conflicting entry is refused.
        let (a, b) = (dir.path().join("a.h5"), dir.path().join("b.h5"));
        let mut part = H5File {
            entries: all.entries.iter().take(3).map(|(k, v)| (k.clone(), v.clone())).collect(),
            ..H5File::default()
        };
        part.save(&a).unwrap();
        part.entries = all.entries.iter().skip(2).map(|(k, v)| (k.clone(), v.clone())).collect();
        part.save(&b).unwrap();
        assert_eq!(merge(&[&a, &b]).unwrap(), all);
        part.entries.insert("k0".into(), entry(99));
        part.save(&b).unwrap();
        assert!(merge(&[&a, &b]).unwrap_err().to_string().contains("`k0` differs"));
    }
}
