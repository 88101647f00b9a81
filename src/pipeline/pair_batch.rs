//! Batched pair steps for collections: how many pairs one fuser + decoder pass runs
//! (`--pair-batch`), and the group runner `covis --pairs`/`--sequence` and `pairs` share.
//!
//! A batch of `B` pairs is one pass over `(2B, …)` features ([`Engine::pair_many`]), which
//! pays where per-op costs do not grow with the batch: a GPU's dispatches and small kernels, and
//! on the CPU the small GEMMs of small configs (the tiny config's pair step runs ≈ 20 % faster
//! per pair in batches of 8; at 1024² the fuser's GEMMs have 8192 rows per pair already). So
//! `auto` measures, on the run's own pairs: after one warm-up group (pipeline compilation, first
//! touches of memory) it times groups of 1, 2, 4, 8 pairs and keeps the size with the lowest
//! pair-step time per pair, stopping at the first size that is not at least 5 % ([`GAIN`])
//! faster per pair than the best so far. Memory grows with the batch (the pair step's
//! activations, ≈ 0.1 GB per pair at 1024²), which is why a size must earn its place.
//! Results do not depend on the batch: every op treats batch rows independently, so a pair's
//! values equal its batch-of-one run up to a split GEMM's summation order
//! (`bench --collection` prints the difference).

use std::time::Duration;
use web_time::Instant;

use super::embed::Embedding;
use super::engine::{Covis, CovisOpts, Engine, Model};
use crate::backend::Backend;
use crate::error::{Error, Result};

/// The largest `--pair-batch`: a group holds its pairs' decoded images and embeddings until its
/// pairs are written (32 images at 16), on top of the cache's budget.
pub const MAX_PAIR_BATCH: usize = 16;
/// The sizes `auto` tries on a GPU, in order.
pub const TRIAL_SIZES: [usize; 4] = [1, 2, 4, 8];
/// How much faster per pair a larger trial size must be to be tried further (5 %).
pub const GAIN: f64 = 0.95;

/// `--pair-batch`: a fixed size, or `auto` (module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum PairBatch {
    #[default]
    Auto,
    Fixed(usize),
}

impl PairBatch {
    /// `auto` or a size `1..=MAX_PAIR_BATCH`.
    pub fn parse(s: &str) -> std::result::Result<Self, String> {
        if s == "auto" {
            return Ok(PairBatch::Auto);
        }
        match s.parse::<usize>() {
            Ok(n) if (1..=MAX_PAIR_BATCH).contains(&n) => Ok(PairBatch::Fixed(n)),
            _ => Err(not_a_size(s)),
        }
    }
}

fn not_a_size(s: &str) -> String {
    format!("`{s}` is not a pair batch size: auto, or a number of pairs from 1 to {MAX_PAIR_BATCH}")
}

/// Picks each group's size ([`PairBatch`]); fed the pair-step time of each group.
#[derive(Clone, Debug)]
pub struct BatchSizer {
    state: State,
    /// `(size, seconds per pair)` of each trial so far.
    pub trials: Vec<(usize, f64)>,
    /// A batch that failed as a whole: its size and error (its pairs ran one by one, and the
    /// run went on at the fastest size tried below it, else 1).
    pub failed: Option<(usize, String)>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum State {
    Fixed(usize),
    /// The first group (pipeline compilation, first touches): size 1, not counted.
    Warmup,
    /// Timing `TRIAL_SIZES[i]`.
    Trial(usize),
}

impl BatchSizer {
    /// The sizer for `choice`; a fixed size outside `1..=MAX_PAIR_BATCH` (one made in code,
    /// not by [`PairBatch::parse`]) is an error.
    pub fn new(choice: PairBatch) -> Result<Self> {
        let state = match choice {
            PairBatch::Fixed(n) if (1..=MAX_PAIR_BATCH).contains(&n) => State::Fixed(n),
            PairBatch::Fixed(n) => return Err(Error::Config(not_a_size(&n.to_string()))),
            PairBatch::Auto => State::Warmup,
        };
        Ok(BatchSizer {
            state,
            trials: Vec::new(),
            failed: None,
        })
    }

    /// A batch of `n > 1` pairs failed as a whole (e.g. out of device memory): no larger batch
    /// is tried again in this run.
    pub fn batch_failed(&mut self, n: usize, err: &Error) {
        log::warn!("a pair step of {n} pairs failed ({err}); its pairs ran one by one");
        let fallback = self
            .trials
            .iter()
            .filter(|t| t.0 < n)
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map_or(1, |t| t.0);
        self.state = State::Fixed(fallback);
        self.failed.get_or_insert((n, err.to_string()));
    }

    /// The size of the next group.
    pub fn next(&self) -> usize {
        match self.state {
            State::Fixed(n) => n,
            State::Warmup => 1,
            State::Trial(i) => TRIAL_SIZES[i],
        }
    }

    /// A group of `n` pairs took `t` in the pair step. Only a full group of the size asked
    /// for counts as a trial.
    pub fn record(&mut self, n: usize, t: Duration) {
        match self.state {
            State::Fixed(_) => {}
            State::Warmup => self.state = State::Trial(0),
            State::Trial(i) => {
                if n != TRIAL_SIZES[i] {
                    return;
                }
                let per = t.as_secs_f64() / n as f64;
                let best = self.best();
                self.trials.push((n, per));
                let better = best.is_none_or(|(_, b)| per <= GAIN * b);
                self.state = if better && i + 1 < TRIAL_SIZES.len() {
                    State::Trial(i + 1)
                } else {
                    State::Fixed(self.best().map_or(1, |(s, _)| s))
                };
            }
        }
    }

    /// The fastest trial so far, `(size, seconds per pair)`.
    fn best(&self) -> Option<(usize, f64)> {
        self.trials
            .iter()
            .copied()
            .min_by(|a, b| a.1.total_cmp(&b.1))
    }

    /// What was run, for the run summary: the size, and the trials behind it.
    pub fn describe(&self) -> String {
        let trials = if self.trials.is_empty() {
            String::new()
        } else {
            let t: Vec<String> = self
                .trials
                .iter()
                .map(|(n, s)| format!("{n}: {:.1} ms", s * 1e3))
                .collect();
            format!(" (measured per pair: {})", t.join(", "))
        };
        let failed = self
            .failed
            .as_ref()
            .map(|(n, e)| format!("; a batch of {n} failed ({e})"))
            .unwrap_or_default();
        match self.state {
            State::Fixed(n) => format!("pair batch {n}{trials}{failed}"),
            _ => format!("pair batch still being measured{trials}{failed}"),
        }
    }
}

/// The pair step of one group: `prepared` holds each pair's embeddings (as `embs` reads them
/// from the caller's item) or the error that kept it from them. The ready pairs run as one
/// batch ([`Engine::pair_many`], timed into `sizer`); a batch that fails as a whole is run
/// again pair by pair, so a pair that breaks the backend costs only itself, and the sizer
/// tries no batch that large again ([`BatchSizer::batch_failed`]). Returns each item
/// with its result, in order.
pub fn pair_group<B: Backend, P>(
    e: &Engine<B>,
    model: &Model<B>,
    o: &CovisOpts,
    sizer: &mut BatchSizer,
    prepared: Vec<Result<P>>,
    embs: impl Fn(&P) -> (&Embedding<B>, &Embedding<B>),
) -> Vec<Result<(P, Covis)>> {
    let mut out: Vec<Option<Result<(P, Covis)>>> = Vec::with_capacity(prepared.len());
    let mut ready: Vec<(usize, P)> = Vec::new();
    for (i, p) in prepared.into_iter().enumerate() {
        match p {
            Ok(p) => {
                ready.push((i, p));
                out.push(None);
            }
            Err(err) => out.push(Some(Err(err))),
        }
    }
    if !ready.is_empty() {
        let refs: Vec<(&Embedding<B>, &Embedding<B>)> =
            ready.iter().map(|(_, p)| embs(p)).collect();
        let t = Instant::now();
        let batch = e.pair_many(model, &refs, o);
        let took = t.elapsed();
        drop(refs);
        let results: Vec<Result<Covis>> = match batch {
            Ok(v) => {
                sizer.record(ready.len(), took);
                v
            }
            Err(err) if ready.len() > 1 => {
                sizer.batch_failed(ready.len(), &err);
                ready
                    .iter()
                    .map(|(_, p)| {
                        let (a, b) = embs(p);
                        e.pair(model, a, b, o)
                    })
                    .collect()
            }
            Err(err) => vec![Err(err)],
        };
        for ((i, p), r) in ready.into_iter().zip(results) {
            out[i] = Some(r.map(|c| (p, c)));
        }
    }
    out.into_iter()
        .map(|r| r.unwrap_or_else(|| Err(Error::Other("internal: a pair without a result".into()))))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(v: f64) -> Duration {
        Duration::from_secs_f64(v / 1e3)
    }

    #[test]
    fn parse_sizes() {
        assert_eq!(PairBatch::parse("auto"), Ok(PairBatch::Auto));
        assert_eq!(PairBatch::parse("1"), Ok(PairBatch::Fixed(1)));
        assert_eq!(PairBatch::parse("16"), Ok(PairBatch::Fixed(16)));
        for bad in ["0", "17", "-1", "two", ""] {
            let e = PairBatch::parse(bad).unwrap_err();
            assert!(e.contains("auto, or a number of pairs from 1 to 16"), "{e}");
        }
        // Sizes made in code are checked too (0 would never advance).
        for n in [0, 17] {
            let e = BatchSizer::new(PairBatch::Fixed(n))
                .unwrap_err()
                .to_string();
            assert!(
                e.contains(&format!("`{n}` is not a pair batch size")),
                "{e}"
            );
        }
    }

    #[test]
    fn fixed_stays_fixed() {
        let mut s = BatchSizer::new(PairBatch::Fixed(3)).unwrap();
        s.record(3, ms(1.0));
        assert_eq!(s.next(), 3);
        assert_eq!(s.describe(), "pair batch 3");
    }

    #[test]
    fn auto_keeps_the_fastest_per_pair() {
        // Warm-up, then 1: 10 ms, 2: 12 ms (6 per pair), 4: 23.2 ms (5.8 per pair: the fastest, but
        // not 5 % faster than 6, so 8 is not tried) → 4.
        let mut s = BatchSizer::new(PairBatch::Auto).unwrap();
        assert_eq!(s.next(), 1);
        s.record(1, ms(500.0));
        assert_eq!(s.next(), 1);
        s.record(1, ms(10.0));
        assert_eq!(s.next(), 2);
        s.record(2, ms(12.0));
        assert_eq!(s.next(), 4);
        s.record(4, ms(23.2));
        assert_eq!(s.next(), 4, "{s:?}");
        assert!(s
            .describe()
            .starts_with("pair batch 4 (measured per pair: 1: 10.0 ms"));
        // Batching slower at once: back to 1.
        let mut s = BatchSizer::new(PairBatch::Auto).unwrap();
        s.record(1, ms(100.0));
        s.record(1, ms(10.0));
        s.record(2, ms(30.0));
        assert_eq!(s.next(), 1);
        // Every size better: the last trial.
        let mut s = BatchSizer::new(PairBatch::Auto).unwrap();
        s.record(1, ms(100.0));
        for (n, t) in [(1, 10.0), (2, 10.0), (4, 10.0), (8, 10.0)] {
            assert_eq!(s.next(), n);
            s.record(n, ms(t));
        }
        assert_eq!(s.next(), 8);
        // A failed batch: the fastest smaller trial from then on.
        let mut s = BatchSizer::new(PairBatch::Auto).unwrap();
        s.record(1, ms(100.0));
        s.record(1, ms(10.0));
        s.record(2, ms(12.0));
        assert_eq!(s.next(), 4);
        s.batch_failed(4, &Error::Other("out of memory".into()));
        assert_eq!(s.next(), 2);
        assert!(
            s.describe()
                .ends_with("; a batch of 4 failed (out of memory)"),
            "{}",
            s.describe()
        );
        let mut s = BatchSizer::new(PairBatch::Fixed(8)).unwrap();
        s.batch_failed(8, &Error::Other("x".into()));
        assert_eq!(s.next(), 1);
        // A short group (the run's last pairs, a pair that failed before its step) is no trial.
        let mut s = BatchSizer::new(PairBatch::Auto).unwrap();
        s.record(1, ms(100.0));
        s.record(1, ms(10.0));
        s.record(1, ms(1.0));
        assert_eq!(s.next(), 2);
    }
}
