//! [`RunLock`]: one writer per run directory (`cuqds run`, `merge`); [`EntryLock`]: one
//! training per checkpoint cache entry (a second process, or thread, waits for it).
//!
//! Two runs writing the same directory would interleave their cells and summaries, so
//! the writer holds an advisory lock on `<dir>/cuqds.lock` for as long as it writes;
//! the file names the holder (`pid`, `host`, `since` in Unix seconds) so that a second
//! run can say who is in the way.
//!
//! Why `flock(2)` and not only a pid file: the kernel releases the lock when its holder
//! dies, however it dies (SIGKILL, OOM killer, node reboot on a local disk), so a stale
//! lock can never block anybody and there is no window between "is the pid alive?" and
//! "take it over" for a second process to slip into. The pid file alone is still
//! written, for the message. `flock` also works across hosts on NFSv4 (Linux emulates
//! it with POSIX locks there). On a file system without locks (`ENOLCK`, `EOPNOTSUPP`,
//! e.g. Lustre mounted without `flock`) the lock falls back to the pid file: a holder on
//! this host whose process is gone (`/proc/<pid>` missing) is stale, anything else
//! blocks (that fallback cannot rule out two runs starting in the same instant).
//!
//! A lock file that is still there but whose lock is free belongs to a run that died
//! without removing it: it is taken over with a warning naming the old holder.
use crate::error::{Error, Result};
use crate::output::OutputError;
use std::fs::File;
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

/// The lock file's name inside a run directory.
pub const LOCK_FILE: &str = "cuqds.lock";

/// A held lock on a run directory; released (and its file removed) on drop.
#[derive(Debug)]
pub struct RunLock {
    path: PathBuf,
    /// Kept open: closing it releases the `flock`.
    _file: File,
}

/// Who holds (or held) a lock, as written in the lock file.
#[derive(Debug, Clone, PartialEq)]
pub struct Holder {
    pub pid: u32,
    pub host: String,
    pub since: u64,
}

impl std::fmt::Display for Holder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "pid {} on host {}, since {} (Unix seconds)",
            self.pid, self.host, self.since
        )
    }
}

impl Holder {
    fn me() -> Self {
        Self {
            pid: std::process::id(),
            host: hostname(),
            since: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs()),
        }
    }

    fn text(&self) -> String {
        format!(
            "pid: {}\nhost: {}\nsince: {}\n",
            self.pid, self.host, self.since
        )
    }

    /// The holder in a lock file's text; `None` for an empty or foreign file.
    pub fn parse(text: &str) -> Option<Self> {
        let field = |k: &str| {
            text.lines()
                .find_map(|l| l.strip_prefix(k)?.strip_prefix(':'))
                .map(str::trim)
        };
        Some(Self {
            pid: field("pid")?.parse().ok()?,
            host: field("host")?.to_string(),
            since: field("since").and_then(|s| s.parse().ok()).unwrap_or(0),
        })
    }

    /// Whether the holder may still be running: always on another host (it cannot be
    /// checked from here), else whether `/proc/<pid>` exists.
    fn may_be_alive(&self) -> bool {
        self.host != hostname() || Path::new(&format!("/proc/{}", self.pid)).exists()
    }
}

/// This host's name (`/proc/sys/kernel/hostname`, else `$HOSTNAME`, else `unknown`).
pub fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "unknown".into())
}

fn io_err<'a>(path: &'a Path, what: &'a str) -> impl FnOnce(std::io::Error) -> Error + 'a {
    move |e| {
        Error::Output(OutputError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::new(e.kind(), format!("{what}: {e}")),
        })
    }
}

/// The outcome of trying the OS lock.
enum Try {
    Locked,
    Busy,
    /// The file system has no locks: fall back to the pid file.
    Unsupported,
}

#[cfg(unix)]
fn try_flock(f: &File) -> std::io::Result<Try> {
    use std::os::unix::io::AsRawFd;
    // SAFETY: flock on a file descriptor this process owns; no memory is shared.
    let rc = unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    if rc == 0 {
        return Ok(Try::Locked);
    }
    let e = std::io::Error::last_os_error();
    match e.raw_os_error() {
        Some(libc::EWOULDBLOCK) => Ok(Try::Busy),
        Some(libc::ENOLCK | libc::EOPNOTSUPP | libc::ENOSYS | libc::EINVAL) => Ok(Try::Unsupported),
        _ => Err(e),
    }
}

#[cfg(not(unix))]
fn try_flock(_: &File) -> std::io::Result<Try> {
    Ok(Try::Unsupported)
}

/// Wait for the exclusive `flock` (a signal that interrupts the wait retries it).
#[cfg(unix)]
fn flock_wait(f: &File) -> std::io::Result<()> {
    use std::os::unix::io::AsRawFd;
    loop {
        // SAFETY: as in `try_flock`.
        if unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX) } == 0 {
            return Ok(());
        }
        let e = std::io::Error::last_os_error();
        if e.kind() != std::io::ErrorKind::Interrupted {
            return Err(e);
        }
    }
}

#[cfg(not(unix))]
fn flock_wait(_: &File) -> std::io::Result<()> {
    Ok(())
}

/// Whether the open `file` is still the file at `path` (the holder removes the file
/// when it finishes; a lock taken on the removed file would guard nothing).
#[cfg(unix)]
fn is_current(file: &File, path: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (file.metadata(), std::fs::metadata(path)) {
        (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
        _ => false,
    }
}

#[cfg(not(unix))]
fn is_current(_: &File, path: &Path) -> bool {
    path.exists()
}

fn busy(dir: &Path, holder: Option<Holder>) -> Error {
    let who = match holder {
        Some(h) => format!("another cuqds process ({h})"),
        None => "another cuqds process (it has not written its pid yet)".into(),
    };
    Error::usage(format!(
        "{} is in use by {who}; wait for it to finish or choose another --out \
         (the lock file is {})",
        dir.display(),
        dir.join(LOCK_FILE).display()
    ))
}

impl RunLock {
    /// Lock run directory `dir` (created if missing), or fail at once (exit 2) naming
    /// the holder. A lock left by a run that died is taken over with a warning.
    pub fn acquire(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(io_err(dir, "cannot create the run directory"))?;
        let path = dir.join(LOCK_FILE);
        // A retry only when the holder removed the file between our open and lock.
        for _ in 0..20 {
            let mut file = std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&path)
                .map_err(io_err(&path, "cannot open the lock file"))?;
            let previous = read_holder(&mut file);
            match try_flock(&file).map_err(io_err(&path, "cannot lock"))? {
                Try::Busy => return Err(busy(dir, previous)),
                Try::Unsupported => {
                    let me = std::process::id();
                    if let Some(h) = previous.as_ref().filter(|h| h.pid != me) {
                        if h.may_be_alive() {
                            return Err(busy(dir, previous));
                        }
                    }
                }
                Try::Locked if !is_current(&file, &path) => continue,
                Try::Locked => {}
            }
            // Read again under the lock: what a dead holder left.
            if let Some(h) = read_holder(&mut file) {
                eprintln!(
                    "warning: {}: taking over the stale lock of a run that is no longer \
                     running ({h})",
                    dir.display()
                );
            }
            write_holder(&mut file, &path)?;
            return Ok(Self { path, _file: file });
        }
        Err(Error::failed(format!(
            "{}: the lock file keeps being replaced; is another cuqds starting there?",
            path.display()
        )))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// A held lock on one checkpoint cache entry, `<cache>/<key>.lock` (issue 25): whoever
/// trains the entry holds it from before it looks into the cache until the entry is
/// saved, so a second process (a shard, a Slurm task) or a second thread of the same
/// process that needs the same checkpoint waits, then finds the entry complete and
/// loads it: one key is never trained twice at once. `flock` locks of separate opens
/// exclude each other also within one process. Released, and the file removed, on
/// drop; on a file system without locks nothing is locked (the cache still works, but
/// two processes may then both train).
#[derive(Debug)]
pub struct EntryLock(Option<RunLock>);

impl EntryLock {
    /// Lock `path` (its directory is created), waiting as long as another holds it;
    /// `waiting` is called once, with the holder, before a wait.
    pub fn wait(path: &Path, waiting: impl FnOnce(Option<Holder>)) -> Result<Self> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(io_err(dir, "cannot create the cache"))?;
        }
        let mut waiting = Some(waiting);
        // A retry only when the holder removed the file between our open and lock.
        for _ in 0..1000 {
            let mut file = std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(path)
                .map_err(io_err(path, "cannot open the lock file"))?;
            match try_flock(&file).map_err(io_err(path, "cannot lock"))? {
                Try::Unsupported => return Ok(Self(None)),
                Try::Busy => {
                    if let Some(w) = waiting.take() {
                        w(read_holder(&mut file));
                    }
                    flock_wait(&file).map_err(io_err(path, "cannot lock"))?;
                }
                Try::Locked => {}
            }
            if !is_current(&file, path) {
                continue;
            }
            write_holder(&mut file, path)?;
            let path = path.to_path_buf();
            return Ok(Self(Some(RunLock { path, _file: file })));
        }
        Err(Error::failed(format!(
            "{}: the lock file keeps being replaced",
            path.display()
        )))
    }

    /// Whether the lock is held (`false` on a file system without locks).
    pub fn held(&self) -> bool {
        self.0.is_some()
    }
}

fn read_holder(file: &mut File) -> Option<Holder> {
    let mut text = String::new();
    file.rewind().ok()?;
    file.read_to_string(&mut text).ok()?;
    Holder::parse(&text)
}

fn write_holder(file: &mut File, path: &Path) -> Result<()> {
    let text = Holder::me().text();
    file.set_len(0)
        .and_then(|_| file.rewind())
        .and_then(|_| file.write_all(text.as_bytes()))
        .and_then(|_| file.sync_all())
        .map_err(io_err(path, "cannot write the lock file"))
}

impl Drop for RunLock {
    fn drop(&mut self) {
        // Removed before the descriptor closes (which releases the lock): a process
        // that opened the old file meanwhile sees that it is gone and starts over.
        let _ = std::fs::remove_file(&self.path);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    #[test]
    fn a_second_lock_fails_naming_the_holder_and_drop_releases_it() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("run");
        let lock = RunLock::acquire(&dir).unwrap();
        let text = std::fs::read_to_string(lock.path()).unwrap();
        assert_eq!(Holder::parse(&text).unwrap().pid, std::process::id());
        let err = RunLock::acquire(&dir).unwrap_err();
        assert_eq!(err.exit_code(), 2);
        let msg = err.to_string();
        assert!(
            msg.contains(&format!("pid {}", std::process::id()))
                && msg.contains(&hostname())
                && msg.contains("run"),
            "{msg}"
        );
        drop(lock);
        assert!(!dir.join(LOCK_FILE).exists(), "removed on drop");
        let again = RunLock::acquire(&dir).unwrap();
        drop(again);
    }

    #[test]
    fn an_entry_lock_waits_for_its_holder_and_names_it() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("cache").join("k.lock");
        let first = EntryLock::wait(&path, |_| panic!("nobody holds it")).unwrap();
        assert!(first.held());
        let order = Mutex::new(Vec::new());
        std::thread::scope(|s| {
            let second = s.spawn(|| {
                let l = EntryLock::wait(&path, |h| {
                    let pid = h.map(|h| h.pid);
                    order.lock().unwrap().push(format!("waits for {pid:?}"));
                })
                .unwrap();
                order.lock().unwrap().push("second".to_string());
                l
            });
            std::thread::sleep(std::time::Duration::from_millis(100));
            order.lock().unwrap().push("first done".to_string());
            drop(first);
            let second = second.join().unwrap();
            assert!(second.held());
        });
        let me = std::process::id();
        assert_eq!(
            *order.lock().unwrap(),
            [
                format!("waits for {:?}", Some(me)),
                "first done".to_string(),
                "second".to_string()
            ]
        );
        assert!(!path.exists(), "removed on drop");
    }

    #[test]
    fn a_stale_lock_file_is_taken_over() {
        let tmp = tempfile::tempdir().unwrap();
        // Left by a killed run: the file stays, its flock went with the process.
        let dead = Holder {
            pid: u32::MAX - 1,
            host: hostname(),
            since: 1,
        };
        std::fs::write(tmp.path().join(LOCK_FILE), dead.text()).unwrap();
        let lock = RunLock::acquire(tmp.path()).unwrap();
        let now = std::fs::read_to_string(lock.path()).unwrap();
        assert_eq!(Holder::parse(&now).unwrap().pid, std::process::id());
    }

    #[test]
    fn holders_parse_and_liveness_is_checked_on_this_host_only() {
        let h = Holder::me();
        assert_eq!(Holder::parse(&h.text()), Some(h.clone()));
        assert_eq!(Holder::parse(""), None);
        assert_eq!(Holder::parse("pid: x\nhost: a\n"), None);
        assert!(h.may_be_alive(), "this process is alive");
        let dead = Holder {
            pid: u32::MAX - 1,
            ..h.clone()
        };
        assert!(!dead.may_be_alive());
        let remote = Holder {
            host: format!("{}-elsewhere", h.host),
            ..dead
        };
        assert!(remote.may_be_alive(), "cannot be checked from here");
    }
}
