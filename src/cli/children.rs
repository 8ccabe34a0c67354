//! The child processes of this run (`bench` runs whole `suncal` and Python processes), so that
//! the signal handler can stop them before it removes the run's temporaries: a signal sent to
//! this process alone (`kill PID`, not a terminal's Ctrl-C to the whole process group) would
//! otherwise leave a child running, writing into a scratch directory the handler has removed.
//!
//! A child's id stays registered until its exit has been seen but before it is reaped
//! (`waitid` with `WNOWAIT`), so [`stop_all`] never signals an id that a reaped child has
//! handed back to the system for reuse.

use std::process::{Child, Command, ExitStatus};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// The running children's ids, `None` once [`stop_all`] has run (the run is exiting: no new
/// child may start).
static CHILDREN: Mutex<Option<Vec<u32>>> = Mutex::new(Some(Vec::new()));

fn children() -> MutexGuard<'static, Option<Vec<u32>>> {
    CHILDREN.lock().unwrap_or_else(|e| e.into_inner())
}

/// Start `cmd` and register it, as one step against [`stop_all`].
fn spawn(cmd: &mut Command) -> std::io::Result<Child> {
    let mut guard = children();
    let Some(list) = guard.as_mut() else {
        return Err(std::io::Error::new(std::io::ErrorKind::Interrupted, "the run is being interrupted"));
    };
    let child = cmd.spawn()?;
    list.push(child.id());
    Ok(child)
}

/// Wait until `child` has exited, unregister it, then reap it. Once [`stop_all`] has taken the
/// registry the child is left unreaped, and this thread parks until the process exits: its id
/// must stay the child's while `stop_all` may still signal it. Should the wait fail, the child
/// is unregistered and left unreaped (its id then stays its own until this process exits).
fn finish(child: &mut Child) -> std::io::Result<ExitStatus> {
    let seen = exited(child.id());
    let stopping = match children().as_mut() {
        Some(list) => {
            list.retain(|&p| p != child.id());
            false
        }
        None => true,
    };
    if stopping {
        loop {
            std::thread::park();
        }
    }
    seen?;
    child.wait()
}

/// Block until process `pid` (a child) has exited, leaving it unreaped.
#[cfg(unix)]
fn exited(pid: u32) -> std::io::Result<()> {
    loop {
        // SAFETY: `info` is a plain C struct that `waitid` fills; an all-zero one is valid.
        let mut info: libc::siginfo_t = unsafe { std::mem::zeroed() };
        // SAFETY: a plain system call on our own child's id with a valid pointer.
        let r = unsafe { libc::waitid(libc::P_PID, pid as libc::id_t, &mut info, libc::WEXITED | libc::WNOWAIT) };
        if r == 0 {
            return Ok(());
        }
        let e = std::io::Error::last_os_error();
        if e.kind() != std::io::ErrorKind::Interrupted {
            return Err(e);
        }
    }
}

/// Without `waitid` (not unix) nothing is waited for here: the child is unregistered at once and
/// reaped by [`Child::wait`], and [`stop_all`] signals nothing there.
#[cfg(not(unix))]
fn exited(_pid: u32) -> std::io::Result<()> {
    Ok(())
}

/// [`Command::status`] of a registered child.
pub fn status(cmd: &mut Command) -> std::io::Result<ExitStatus> {
    let mut child = spawn(cmd)?;
    finish(&mut child)
}

/// [`Command::status`] of a registered child with its stderr piped and read to its end (stdout
/// as `cmd` sets it).
pub fn status_and_stderr(cmd: &mut Command) -> std::io::Result<(ExitStatus, Vec<u8>)> {
    use std::io::Read as _;
    let mut child = spawn(cmd.stderr(std::process::Stdio::piped()))?;
    let mut stderr = Vec::new();
    if let Some(mut p) = child.stderr.take() {
        let _ = p.read_to_end(&mut stderr);
    }
    Ok((finish(&mut child)?, stderr))
}

/// How long [`stop_all`] waits for the children to exit after its signal.
const STOP_WAIT: Duration = Duration::from_secs(5);

/// Send `signal` to every running child, refuse new ones, and wait (up to five seconds) until
/// each has exited; returns how many were signalled. A child that outlives the wait is killed.
pub fn stop_all(signal: i32) -> usize {
    let pids = children().take().unwrap_or_default();
    for &pid in &pids {
        send(pid, signal);
    }
    let t0 = Instant::now();
    while !pids.iter().all(|&p| gone(p)) && t0.elapsed() < STOP_WAIT {
        std::thread::sleep(Duration::from_millis(5));
    }
    for &pid in pids.iter().filter(|&&p| !gone(p)) {
        send(pid, 9);
    }
    pids.len()
}

/// Signal `pid`, which [`stop_all`] has taken from the registry: its waiter cannot have reaped
/// it yet (it unregisters first), so the id is still that child's, running or a zombie.
#[cfg(unix)]
fn send(pid: u32, signal: i32) {
    // SAFETY: a plain system call; the id is our unreaped child's.
    unsafe { libc::kill(pid as libc::pid_t, signal) };
}

#[cfg(not(unix))]
fn send(_pid: u32, _signal: i32) {}

/// Whether child `pid` has exited (a zombie counts: it holds no files and writes nothing).
#[cfg(target_os = "linux")]
fn gone(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| s.rsplit_once(')').is_none_or(|(_, rest)| rest.trim_start().starts_with(['Z', 'X'])))
        .unwrap_or(true)
}

#[cfg(not(target_os = "linux"))]
fn gone(_pid: u32) -> bool {
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Exit codes and stderr as std's, and a registry left empty.
    #[cfg(unix)]
    #[test]
    fn status_and_stderr_are_stds_and_leave_no_child_registered() {
        let run = || {
            let mut c = Command::new("sh");
            c.args(["-c", "echo out; echo err >&2; exit 3"]).stdout(std::process::Stdio::null());
            c
        };
        let (status_ours, err) = status_and_stderr(&mut run()).unwrap();
        let std = run().output().unwrap();
        assert_eq!((status_ours.code(), err), (Some(3), std.stderr));
        assert_eq!(status(&mut Command::new("true")).unwrap().code(), Some(0));
        assert_eq!(children().as_ref().map(Vec::len), Some(0));
    }
}
