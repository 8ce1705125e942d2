//! Resident memory of this process, from /proc/self/status (Linux; None elsewhere).

fn status_kb(field: &str) -> Option<f64> {
    let text = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = text.lines().find(|l| l.starts_with(field))?;
    line[field.len()..]
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse::<f64>()
        .ok()
}

/// Peak resident set size so far (VmHWM), in MiB.
pub(crate) fn peak_rss_mb() -> Option<f64> {
    status_kb("VmHWM:").map(|kb| kb / 1024.0)
}

/// Current resident set size (VmRSS), in MiB.
pub(crate) fn rss_mb() -> Option<f64> {
    status_kb("VmRSS:").map(|kb| kb / 1024.0)
}

/// The CPU model name (first `model name` of /proc/cpuinfo) and the CPUs this process may use.
pub(crate) fn machine() -> (String, usize) {
    let name = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into());
    let cpus = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    (name, cpus)
}

/// Pins this process, and every thread it starts from now on, to the CPU it runs on now; that CPU,
/// or None where the system refuses (or is not Linux). With one thread per side, `surgwam bench`
/// pins itself and its alternating PyTorch peers to one CPU, so that a slow spell of one core of a
/// shared machine cannot fall on one side only.
pub(crate) fn pin_to_current_cpu() -> Option<usize> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: plain libc calls on a zeroed, then filled, cpu_set_t of the right size.
        unsafe {
            let cpu = libc::sched_getcpu();
            if cpu < 0 {
                return None;
            }
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(cpu as usize, &mut set);
            (libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0).then_some(cpu as usize)
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        None
    }
}
