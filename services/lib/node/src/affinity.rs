//! CPU affinity: a service (`cpus = [..]` on its `[[service]]` entry) or a replay (`--cpus`)
//! kept to chosen cores, so that the processes of one frame's path share a core's caches and
//! do not compete with a source's frame copy.

use rustix::thread::{CpuSet, sched_getaffinity, sched_setaffinity};

#[derive(Debug, thiserror::Error)]
pub enum AffinityError {
    #[error("no CPUs given")]
    Empty,
    #[error("CPU {cpu} is not available to this process (allowed: {allowed})")]
    NotAllowed { cpu: usize, allowed: String },
    #[error("cannot read this process's CPU affinity: {0}")]
    Get(#[source] rustix::io::Errno),
    #[error("cannot set the CPU affinity to {cpus:?}: {source}")]
    Set {
        cpus: Vec<usize>,
        #[source]
        source: rustix::io::Errno,
    },
}

/// The CPUs this process may run on, ascending.
pub fn allowed_cpus() -> Result<Vec<usize>, AffinityError> {
    let set = sched_getaffinity(None).map_err(AffinityError::Get)?;
    Ok((0..CpuSet::MAX_CPU).filter(|&c| set.is_set(c)).collect())
}

/// `cpus` as a list for messages: `0-3,6`.
pub fn format_cpus(cpus: &[usize]) -> String {
    let mut parts = Vec::new();
    let mut i = 0;
    while i < cpus.len() {
        let start = cpus[i];
        while i + 1 < cpus.len() && cpus[i + 1] == cpus[i] + 1 {
            i += 1;
        }
        parts.push(if cpus[i] == start {
            start.to_string()
        } else {
            format!("{start}-{}", cpus[i])
        });
        i += 1;
    }
    parts.join(",")
}

/// Whether every one of `cpus` is one this process may run on (what a launch file is checked
/// against before any process starts).
pub fn check_cpus(cpus: &[usize]) -> Result<(), AffinityError> {
    if cpus.is_empty() {
        return Err(AffinityError::Empty);
    }
    let allowed = allowed_cpus()?;
    match cpus.iter().find(|c| !allowed.contains(c)) {
        Some(&cpu) => Err(AffinityError::NotAllowed {
            cpu,
            allowed: format_cpus(&allowed),
        }),
        None => Ok(()),
    }
}

/// Keeps the calling thread, and the threads it starts afterwards, to `cpus`. Called first
/// thing in a process, it holds for the whole process.
pub fn pin_to(cpus: &[usize]) -> Result<(), AffinityError> {
    check_cpus(cpus)?;
    let mut set = CpuSet::new();
    for &c in cpus {
        set.set(c);
    }
    sched_setaffinity(None, &set).map_err(|source| AffinityError::Set {
        cpus: cpus.to_vec(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pinned_thread_and_its_children_run_where_they_were_put() {
        let allowed = allowed_cpus().unwrap();
        let last = *allowed.last().unwrap();
        std::thread::spawn(move || {
            pin_to(&[last]).unwrap();
            assert_eq!(allowed_cpus().unwrap(), vec![last]);
            let child = std::thread::spawn(|| allowed_cpus().unwrap()).join().unwrap();
            assert_eq!(child, vec![last]);
        })
        .join()
        .unwrap();
        // The test's own thread is untouched.
        assert_eq!(allowed_cpus().unwrap(), allowed);
    }

    #[test]
    fn cpus_this_process_cannot_use_are_refused_with_what_it_can() {
        let allowed = allowed_cpus().unwrap();
        let beyond = CpuSet::MAX_CPU - 1;
        let e = check_cpus(&[allowed[0], beyond]).unwrap_err();
        assert!(
            matches!(e, AffinityError::NotAllowed { cpu, .. } if cpu == beyond),
            "{e}"
        );
        assert!(e.to_string().contains(&format_cpus(&allowed)), "{e}");
        assert!(matches!(check_cpus(&[]), Err(AffinityError::Empty)));
        assert!(check_cpus(&allowed).is_ok());
    }

    #[test]
    fn cpu_lists_are_written_as_ranges() {
        assert_eq!(format_cpus(&[0, 1, 2, 3, 6, 8, 9]), "0-3,6,8-9");
        assert_eq!(format_cpus(&[1]), "1");
        assert_eq!(format_cpus(&[]), "");
    }
}
