//! The environment variables that change what the engine does, each read by one parser here and
//! used by every front end (CLI, C ABI, Python): a value that does not parse is an error naming
//! the variable and what it accepts, never silently read as the default.

use crate::error::{Error, Result};

/// CPU backend threads when no `--threads` / `threads=` is given.
pub const THREADS: &str = "SAMATCHER_THREADS";
/// `0`: create the GPU pipelines on first use instead of at model load.
pub const PRECOMPILE: &str = "SAMATCHER_PRECOMPILE";
/// `1`: keep the driver-side bounds checks in every shader.
pub const CHECKED: &str = "SAMATCHER_CHECKED";

/// The most CPU threads accepted: this many per logical CPU of the machine. More only adds
/// scheduling overhead (1000 threads made a 50 ms forward take 21 s on 2 cores).
pub const THREADS_PER_CPU: usize = 4;

/// The machine's logical CPUs (1 where it cannot be read).
pub fn logical_cpus() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// The largest thread count accepted on this machine ([`THREADS_PER_CPU`] per logical CPU).
pub fn max_threads() -> usize {
    logical_cpus().saturating_mul(THREADS_PER_CPU)
}

/// Checks a thread count `n` given by `from` (a flag, a variable or an argument name).
pub fn check_threads(n: usize, from: &str) -> Result<usize> {
    let max = max_threads();
    if n == 0 {
        return Err(Error::Input(format!(
            "{from}: the thread count must be at least 1"
        )));
    }
    if n > max {
        return Err(Error::Input(format!(
            "{from}: {n} threads is more than this machine can use ({} logical CPUs; at most \
             {max} = {THREADS_PER_CPU} per CPU)",
            logical_cpus()
        )));
    }
    Ok(n)
}

/// A thread count as text (`from` names where it came from).
pub fn parse_threads(s: &str, from: &str) -> Result<usize> {
    match s.trim().parse::<usize>() {
        Ok(n) => check_threads(n, from),
        Err(_) => Err(Error::Input(format!(
            "{from}: `{s}` is not a thread count (a positive integer, at most {})",
            max_threads()
        ))),
    }
}

/// A variable's value: `None` when unset or empty, an error when not Unicode.
fn var(name: &str) -> Result<Option<String>> {
    match std::env::var(name) {
        Ok(s) if s.trim().is_empty() => Ok(None),
        Ok(s) => Ok(Some(s)),
        Err(std::env::VarError::NotPresent) => Ok(None),
        Err(e) => Err(Error::Input(format!("{name}: {e}"))),
    }
}

/// `SAMATCHER_THREADS` (`None`: unset).
pub fn threads() -> Result<Option<usize>> {
    var(THREADS)?
        .map(|s| parse_threads(&s, THREADS))
        .transpose()
}

/// A switch: `1`/`true`/`yes`/`on` or `0`/`false`/`no`/`off` (any case).
pub fn parse_switch(s: &str, name: &str) -> Result<bool> {
    match s.trim().to_ascii_lowercase().as_str() {
        "1" | "true" | "yes" | "on" => Ok(true),
        "0" | "false" | "no" | "off" => Ok(false),
        _ => Err(Error::Input(format!(
            "{name}=`{s}`: not a switch (use 1 or 0; true/false, yes/no and on/off are accepted)"
        ))),
    }
}

fn switch(name: &str, default: bool) -> Result<bool> {
    var(name)?.map_or(Ok(default), |s| parse_switch(&s, name))
}

/// `SAMATCHER_PRECOMPILE` (default on).
pub fn precompile() -> Result<bool> {
    switch(PRECOMPILE, true)
}

/// `SAMATCHER_CHECKED` (default off).
pub fn checked() -> Result<bool> {
    switch(CHECKED, false)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thread_counts_are_bounded() {
        assert_eq!(parse_threads(" 1 ", "x").unwrap(), 1);
        assert_eq!(
            parse_threads(&max_threads().to_string(), "x").unwrap(),
            max_threads()
        );
        for bad in [
            "0",
            "-1",
            "abc",
            "1.5",
            "100000",
            &(max_threads() + 1).to_string(),
        ] {
            let e = parse_threads(bad, THREADS).unwrap_err().to_string();
            assert!(e.contains(THREADS), "{bad}: {e}");
        }
    }

    #[test]
    fn switches_parse_or_fail() {
        for (s, v) in [
            ("1", true),
            ("TRUE", true),
            ("on", true),
            ("0", false),
            ("no", false),
        ] {
            assert_eq!(parse_switch(s, PRECOMPILE).unwrap(), v);
        }
        for bad in ["2", "maybe", "01"] {
            let e = parse_switch(bad, CHECKED).unwrap_err().to_string();
            assert!(e.contains(CHECKED) && e.contains(bad), "{e}");
        }
    }
}
