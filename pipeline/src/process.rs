//! The few things the launchers and the bench do to the processes they start: signal
//! one, reap one with its resource usage, read what every reaped child used, make one
//! die with its parent, read a line it wrote, list the CPUs this process may use and pin
//! a child to some of them before it runs. One place, so that the `unsafe` around these
//! system calls is written (and argued) once.

use std::os::unix::process::CommandExt;
use std::process::Command;

/// CPU time and peak memory of a reaped child (from `wait4`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Usage {
    pub pid: i32,
    pub user_s: f64,
    pub sys_s: f64,
    pub max_rss_kib: i64,
}

fn seconds(t: libc::timeval) -> f64 {
    t.tv_sec as f64 + t.tv_usec as f64 * 1e-6
}

/// Sends `sig` to `pid`, a child of this process that has not been reaped yet (so its
/// pid cannot have been reused). Errors (the child already exited) are ignored.
pub fn send_signal(pid: i32, sig: i32) {
    // SAFETY: kill(2) takes plain integers; the caller passes a pid it spawned and has
    // not reaped, and a signal number from libc's constants.
    unsafe {
        libc::kill(pid, sig);
    }
}

/// Reaps `pid` if it has exited; returns its wait status and resource usage. Never
/// blocks.
pub fn try_reap(pid: i32) -> Option<(libc::c_int, Usage)> {
    let mut status: libc::c_int = 0;
    // SAFETY: all-zero bytes are a valid `rusage` (plain integers and timevals).
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: `status` and `ru` are valid out-pointers; WNOHANG never blocks.
    let r = unsafe { libc::wait4(pid, &mut status, libc::WNOHANG, &mut ru) };
    (r == pid).then(|| {
        (
            status,
            Usage {
                pid,
                user_s: seconds(ru.ru_utime),
                sys_s: seconds(ru.ru_stime),
                max_rss_kib: ru.ru_maxrss,
            },
        )
    })
}

/// User and system CPU seconds of every child this process has reaped so far, and of
/// their reaped children (`getrusage(RUSAGE_CHILDREN)`); zeros if the call fails.
pub fn children_cpu() -> (f64, f64) {
    // SAFETY: `rusage` is plain old data, valid when zeroed.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: a valid `who` and a valid out-pointer; getrusage only writes `ru`.
    let r = unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, &mut ru) };
    if r != 0 {
        return (0.0, 0.0);
    }
    (seconds(ru.ru_utime), seconds(ru.ru_stime))
}

/// The CPUs this process may run on (`sched_getaffinity`), ascending.
pub fn allowed_cpus() -> std::io::Result<Vec<usize>> {
    // SAFETY: cpu_set_t is plain old data, valid when zeroed.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: pid 0 = this thread; the size and pointer describe `set`.
    let r = unsafe { libc::sched_getaffinity(0, size_of::<libc::cpu_set_t>(), &mut set) };
    if r != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok((0..libc::CPU_SETSIZE as usize)
        // SAFETY: c < CPU_SETSIZE; CPU_ISSET only reads the set.
        .filter(|&c| unsafe { libc::CPU_ISSET(c, &set) })
        .collect())
}

/// Why a CPU set cannot be built.
#[derive(Debug, thiserror::Error)]
#[error("CPU {cpu} is out of range (at most {max})")]
pub struct CpuOutOfRange {
    pub cpu: usize,
    pub max: usize,
}

/// The next line a child wrote to a pipe, without its newline (what there is at the end
/// of its output; invalid UTF-8 replaced). Byte by byte: a buffered reader would keep
/// what follows the line, which the caller may want to pass on as it is.
pub fn read_line(out: &mut impl std::io::Read) -> String {
    let mut bytes = Vec::new();
    let mut b = [0u8; 1];
    while let Ok(1) = out.read(&mut b) {
        if b[0] == b'\n' {
            break;
        }
        bytes.push(b[0]);
    }
    String::from_utf8_lossy(&bytes).into_owned()
}

/// Makes `cmd`'s child get SIGTERM when this process dies (`PR_SET_PDEATHSIG`), so that
/// a supervisor killed with SIGKILL leaves no stage behind. Ask it only from the thread
/// that stays alive as long as the children should (the signal follows the thread that
/// forked).
pub fn die_with_parent(cmd: &mut Command) {
    // SAFETY: the closure runs in the forked child before exec and only calls
    // prctl(2), which is async-signal-safe; it allocates nothing and takes no locks.
    unsafe {
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
}

/// Makes `cmd`'s child run on `cpus` only (its affinity is set between fork and exec,
/// so everything it starts inherits it).
pub fn pin(cmd: &mut Command, cpus: &[usize]) -> Result<(), CpuOutOfRange> {
    let max = libc::CPU_SETSIZE as usize - 1;
    // SAFETY: cpu_set_t is plain old data, valid when zeroed.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for &cpu in cpus {
        if cpu > max {
            return Err(CpuOutOfRange { cpu, max });
        }
        // SAFETY: cpu < CPU_SETSIZE (checked above); CPU_SET only writes the set.
        unsafe { libc::CPU_SET(cpu, &mut set) };
    }
    // The closure runs in the forked child before exec; it only calls
    // sched_setaffinity(2) (a plain syscall, async-signal-safe) on a set built before the
    // fork, and builds an io::Error from errno without allocating.
    // SAFETY: only async-signal-safe work between fork and exec, as said above.
    unsafe {
        cmd.pre_exec(move || {
            if libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A child that exits is reaped once with its status; signalling a running one ends
    /// it; CPUs past the set's size are refused.
    // The children are reaped by `try_reap` (wait4), not through std's handles.
    #[allow(clippy::zombie_processes)]
    #[test]
    fn reap_signal_and_pin() {
        let child = Command::new("true").spawn().unwrap();
        let pid = child.id() as i32;
        let reaped = loop {
            if let Some(r) = try_reap(pid) {
                break r;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        };
        assert!(libc::WIFEXITED(reaped.0) && libc::WEXITSTATUS(reaped.0) == 0);
        assert_eq!(reaped.1.pid, pid);
        assert!(try_reap(pid).is_none(), "reaped twice");

        let sleeper = Command::new("sleep").arg("30").spawn().unwrap();
        let pid = sleeper.id() as i32;
        send_signal(pid, libc::SIGTERM);
        let (status, _) = loop {
            if let Some(r) = try_reap(pid) {
                break r;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        };
        assert!(libc::WIFSIGNALED(status) && libc::WTERMSIG(status) == libc::SIGTERM);

        let mut cmd = Command::new("true");
        assert!(pin(&mut cmd, &[libc::CPU_SETSIZE as usize]).is_err());
        let first = allowed_cpus().unwrap()[0];
        assert!(pin(&mut cmd, &[first]).is_ok());
        assert!(cmd.status().unwrap().success());
    }
}
