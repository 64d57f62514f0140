//! Timing in rounds, so that a ratio compares cases timed under the same conditions. Each case
//! is loaded and run once (its first run, which pays for plans and first touches), then round
//! by round every loaded case runs once in turn: a slow spell of this (shared, noisy) machine
//! then falls on all of them alike, where timing each case's repeats back to back would put it
//! on the one whose turn it was (an unchanged case can differ by a third from one run of the
//! bench to the next on a shared machine).
//!
//! Cases are loaded in groups whose engines fit in memory together (all of them in one,
//! unless they are large): a group ends before the next case's engines might not fit, judged
//! by the most memory one case's engines took so far, and its engines are dropped before the
//! next group's are loaded. (onnxruntime's sessions keep their arenas: with all four runtimes
//! of the pipeline side by side at the larger image sizes, they would not fit together.)

use std::fmt::Display;
use std::time::{Duration, Instant};

use crate::error::Result;

/// The pause before each timed run: onnxruntime's threads spin after a run and rayon's before
/// they sleep, and either would take a core from the next case (a process runs one of them at
/// a time).
const SETTLE: Duration = Duration::from_millis(30);

/// A case's samples, in ms: for each of its stages, the first run and then one per round.
pub struct Timed<C> {
    pub case: C,
    pub samples: Vec<Vec<f64>>,
}

pub struct Rounds<C> {
    /// In the order of the cases.
    pub timed: Vec<Timed<C>>,
    /// The cases each group held, where memory made more than one.
    pub groups: Vec<Vec<C>>,
}

impl<C: Display> Rounds<C> {
    /// A line for the report where the cases could not all be held at once.
    pub fn note(&self, what: &str) -> Option<String> {
        (!self.groups.is_empty()).then(|| {
            let groups: Vec<String> =
                self.groups.iter().map(|g| g.iter().map(|c| c.to_string()).collect::<Vec<_>>().join(", ")).collect();
            format!(
                "{what} timed in groups one after another, their engines together too large for memory: {}",
                groups.join(" | ")
            )
        })
    }
}

/// Times `stages` stages of each case (`run(loaded, stage)`) in `repeats` rounds (at least
/// one), each case loaded by `load` when its group starts; progress lines begin with `title`.
pub fn in_rounds<C: Clone + Display, L>(
    cases: &[C],
    stages: usize,
    repeats: usize,
    memory: Budget,
    load: impl Fn(&C) -> Result<L>,
    run: impl Fn(&L, usize) -> Result<()>,
    (title, progress): (&str, &dyn Fn(&str)),
) -> Result<Rounds<C>> {
    let time_round = |loaded: &L, samples: &mut [Vec<f64>]| -> Result<()> {
        for (stage, samples) in samples.iter_mut().enumerate() {
            std::thread::sleep(SETTLE);
            let start = Instant::now();
            run(loaded, stage)?;
            samples.push(start.elapsed().as_secs_f64() * 1e3);
        }
        Ok(())
    };
    let mut rounds = Rounds { timed: Vec::new(), groups: Vec::new() };
    let finish = |group: &mut Vec<(C, L, Vec<Vec<f64>>)>, rounds: &mut Rounds<C>| -> Result<()> {
        for round in 1..=repeats.max(1) {
            progress(&format!("{title} round {round}"));
            for (_, loaded, samples) in group.iter_mut() {
                time_round(loaded, samples)?;
            }
        }
        rounds.groups.push(group.iter().map(|(case, ..)| case.clone()).collect());
        rounds.timed.extend(group.drain(..).map(|(case, _, samples)| Timed { case, samples }));
        Ok(())
    };
    let mut group = Vec::new();
    let mut largest = 0;
    for case in cases {
        if !group.is_empty() && !memory.fits(largest) {
            finish(&mut group, &mut rounds)?;
        }
        let before = resident();
        progress(&format!("{title} {case}: load"));
        let loaded = load(case)?;
        let mut samples = vec![Vec::new(); stages];
        time_round(&loaded, &mut samples)?;
        largest = largest.max(resident().zip(before).map_or(0, |(after, before)| after.saturating_sub(before)));
        group.push((case.clone(), loaded, samples));
    }
    finish(&mut group, &mut rounds)?;
    if rounds.groups.len() == 1 {
        rounds.groups.clear();
    }
    Ok(rounds)
}

/// The bytes this process may grow to, as the bench sees it on Linux (elsewhere it assumes
/// that everything fits).
#[derive(Clone, Copy, Debug)]
pub struct Budget(Option<u64>);

impl Budget {
    /// `bytes`, or what this process holds and the machine has available now.
    pub fn new(bytes: Option<u64>) -> Self {
        Self(bytes.or_else(|| Some(resident()? + available()?)))
    }

    /// Whether `more` bytes fit beside what this process holds, with a fifth of the budget to
    /// spare (the estimate is one case's engines, and the next may take more).
    pub fn fits(&self, more: u64) -> bool {
        match (self.0, resident()) {
            (Some(budget), Some(resident)) => (resident + more) as f64 <= 0.8 * budget as f64,
            _ => true,
        }
    }
}

/// This process's resident bytes (`VmRSS`).
fn resident() -> Option<u64> {
    kilobytes("/proc/self/status", "VmRSS:")
}

/// The machine's available memory (`MemAvailable`), in bytes.
fn available() -> Option<u64> {
    kilobytes("/proc/meminfo", "MemAvailable:")
}

/// The value of the line `key … kB` of `file`, in bytes.
fn kilobytes(file: &str, key: &str) -> Option<u64> {
    let text = std::fs::read_to_string(file).ok()?;
    let line = text.lines().find(|l| l.starts_with(key))?;
    let kb: u64 = line[key.len()..].split_whitespace().next()?.parse().ok()?;
    Some(kb * 1024)
}

#[cfg(test)]
mod tests {
    use std::cell::RefCell;

    use super::*;

    /// The order in which `in_rounds` loads and runs three cases of two stages.
    fn order(memory: Budget) -> (Vec<String>, Rounds<char>) {
        let log = RefCell::new(Vec::new());
        let rounds = in_rounds(
            &['a', 'b', 'c'],
            2,
            2,
            memory,
            |&case| {
                log.borrow_mut().push(format!("load {case}"));
                Ok(case)
            },
            |&case, stage| {
                log.borrow_mut().push(format!("{case}{stage}"));
                Ok(())
            },
            ("test", &|_| {}),
        )
        .unwrap();
        (log.into_inner(), rounds)
    }

    /// With room for all, every case is loaded and run once, then the rounds take each case in
    /// turn: no case runs twice before every other has run once.
    #[test]
    fn rounds_take_every_case_in_turn() {
        let (log, rounds) = order(Budget::new(Some(u64::MAX)));
        let expected = "load a,a0,a1,load b,b0,b1,load c,c0,c1,a0,a1,b0,b1,c0,c1,a0,a1,b0,b1,c0,c1";
        assert_eq!(log.join(","), expected);
        assert!(rounds.groups.is_empty() && rounds.note("cases").is_none());
        let cases: Vec<char> = rounds.timed.iter().map(|t| t.case).collect();
        assert_eq!(cases, ['a', 'b', 'c']);
        // A first run and two rounds of each stage.
        assert!(rounds.timed.iter().all(|t| t.samples.len() == 2 && t.samples.iter().all(|s| s.len() == 3)));
    }

    /// With no memory to spare, each case is loaded, timed and dropped before the next, and
    /// the note says so.
    #[test]
    #[cfg_attr(not(target_os = "linux"), ignore = "reads this process's memory from /proc")]
    fn cases_too_large_together_are_timed_one_after_another() {
        let (log, rounds) = order(Budget::new(Some(0)));
        let expected = "load a,a0,a1,a0,a1,a0,a1,load b,b0,b1,b0,b1,b0,b1,load c,c0,c1,c0,c1,c0,c1";
        assert_eq!(log.join(","), expected);
        assert_eq!(
            rounds.note("cases").unwrap(),
            "cases timed in groups one after another, their engines together too large for memory: a | b | c"
        );
        assert!(Budget::new(Some(u64::MAX)).fits(1 << 30));
    }
}
