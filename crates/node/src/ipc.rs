//! Node setup shared by every focusd process: the iceoryx2 root directory, checked before it
//! is trusted; a shared-memory namespace of the deployment's own; room in `/dev/shm` checked
//! before anything is written there; dead-node cleanup.
//!
//! Every file iceoryx2 makes in `/dev/shm` starts with the global prefix, which focusd derives
//! from the root directory ([`shm_prefix`]: `fd` + FNV-1a of the root path + `_`). So the
//! processes of one deployment (one root) share a namespace, and nothing another user or
//! another iceoryx2 application creates can collide with it — including iceoryx2's host-wide
//! node counter (the "global management segment"), which iceoryx2 creates world-writable: it
//! is checked before a node is made and made owner-only afterwards.

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use focusd_core::config::{Config, IPC_ROOT_ENV};
use iceoryx2::prelude::*;

/// The service type every focusd process uses (inter-process, single-threaded ports).
pub type Ipc = ipc::Service;

/// A node of that service type.
pub type IpcNode = Node<Ipc>;

/// Where POSIX shared memory lives.
pub const SHM_DIR: &str = "/dev/shm";

/// Room a process needs in `/dev/shm` for its node and small services (stats, events).
pub const NODE_SHM_BYTES: u64 = 4 << 20;

/// The end of iceoryx2 0.10's global management segment's file name.
const MGMT_SUFFIX: &str = "node.0_10_0.global_mgmt";

/// Why a node could not be created.
#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    /// The root directory is not a usable path.
    #[error("iceoryx2 root directory {0:?} is not a valid absolute path; set publish.ipc-root (or FOCUSD_IPC_ROOT) to an absolute directory such as /run/focusd/iceoryx2")]
    BadRoot(String),
    /// The root directory could not be created.
    #[error("cannot create iceoryx2 root directory {path}: {source}; create it (mode 0700, owned by the user that runs focusd) or point publish.ipc-root (or FOCUSD_IPC_ROOT) elsewhere")]
    CreateRoot {
        /// The directory.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// The root exists but is not safe to use.
    #[error("iceoryx2 root directory {path} {why}; {fix}")]
    UntrustedRoot {
        /// The directory.
        path: String,
        /// What is wrong with it.
        why: String,
        /// What to do.
        fix: &'static str,
    },
    /// A file in `/dev/shm` of this root's namespace is not ours or is broken.
    #[error("{path} {why}; {fix}")]
    SharedFile {
        /// The file.
        path: String,
        /// What is wrong with it.
        why: String,
        /// What to do.
        fix: String,
    },
    /// `/dev/shm` cannot hold what this process needs.
    #[error("{dir} has {free_mib} MiB free but {what} needs {need_mib} MiB; free it (stale focusd files start with {prefix}) or enlarge it to at least {size_gib} GiB (mount -o remount,size={size_gib}G /dev/shm; in a container docker run --shm-size={size_gib}g)")]
    NoRoom {
        /// The directory.
        dir: &'static str,
        /// Free MiB.
        free_mib: u64,
        /// Needed MiB.
        need_mib: u64,
        /// Who needs it.
        what: String,
        /// This deployment's file prefix.
        prefix: String,
        /// The size `/dev/shm` would need, GiB.
        size_gib: u64,
    },
    /// iceoryx2 refused.
    #[error("cannot create iceoryx2 node {name:?}: {detail}")]
    Create {
        /// Node name.
        name: String,
        /// iceoryx2's error.
        detail: String,
    },
}

/// The root directory `cfg` names (`FOCUSD_IPC_ROOT`, else `publish.ipc-root`), else the
/// user's own default: `$XDG_RUNTIME_DIR/focusd`, else `/tmp/focusd-<uid>`.
#[must_use]
pub fn root_dir(cfg: &Config) -> PathBuf {
    cfg.ipc_root().unwrap_or_else(
        || match std::env::var_os("XDG_RUNTIME_DIR").map(PathBuf::from) {
            Some(dir) if dir.is_absolute() && dir.is_dir() => dir.join("focusd"),
            _ => PathBuf::from(format!(
                "/tmp/focusd-{}",
                rustix::process::geteuid().as_raw()
            )),
        },
    )
}

/// The prefix of every file in `/dev/shm` of the deployment whose root is `root`: `fd`, the
/// 32-bit FNV-1a hash of the root path (without a trailing `/`) in 8 lowercase hex digits,
/// `_`. The Python reader derives the same.
#[must_use]
pub fn shm_prefix(root: &Path) -> String {
    let text = root.to_string_lossy();
    let mut h: u32 = 0x811c_9dc5;
    for b in text.trim_end_matches('/').bytes() {
        h ^= u32::from(b);
        h = h.wrapping_mul(0x0100_0193);
    }
    format!("fd{h:08x}_")
}

/// Refuses a root another user could have planted or can write into.
fn check_root(root: &Path) -> Result<(), NodeError> {
    let path = root.display().to_string();
    let untrusted = |why: String, fix| NodeError::UntrustedRoot {
        path: path.clone(),
        why,
        fix,
    };
    let meta = std::fs::metadata(root).map_err(|e| NodeError::CreateRoot {
        path: path.clone(),
        source: e,
    })?;
    if !meta.is_dir() {
        return Err(untrusted(
            "is not a directory".into(),
            "point publish.ipc-root (or FOCUSD_IPC_ROOT) at a directory",
        ));
    }
    let mode = meta.permissions().mode();
    if mode & 0o002 != 0 {
        return Err(untrusted(
            format!("is writable by every user (mode {:o})", mode & 0o7777),
            "chmod o-w it, or use a directory only its owner can write (mode 0700)",
        ));
    }
    let euid = rustix::process::geteuid().as_raw();
    let owner = meta.uid();
    if rustix::fs::access(
        root,
        rustix::fs::Access::WRITE_OK | rustix::fs::Access::EXEC_OK,
    )
    .is_err()
    {
        return Err(untrusted(
            format!("belongs to uid {owner} and you (uid {euid}) cannot write it"),
            "run as its owner (sudo -u focusd …) or as root, or point FOCUSD_IPC_ROOT at a directory of yours",
        ));
    }
    if owner == euid || owner == 0 {
        return Ok(());
    }
    // Root may use a directory of another (system) user, as long as nobody but that user
    // could have put it there.
    let parent_safe = root
        .parent()
        .and_then(|p| std::fs::metadata(p).ok())
        .is_some_and(|p| p.permissions().mode() & 0o002 == 0);
    if euid == 0 && parent_safe {
        return Ok(());
    }
    Err(untrusted(
        format!("belongs to uid {owner}, not to you (uid {euid})"),
        if euid == 0 {
            "it lies in a directory anyone can write, so anyone could have made it: remove it, or use a root directory in a place only its owner can write"
        } else {
            "run as its owner (sudo -u focusd …) or as root, or point FOCUSD_IPC_ROOT at a directory of yours"
        },
    ))
}

/// The files in `/dev/shm` whose names start with `prefix` and end with `suffix`.
fn shm_files(prefix: &str, suffix: &str) -> Vec<PathBuf> {
    std::fs::read_dir(SHM_DIR)
        .map(|d| {
            d.filter_map(Result::ok)
                .map(|e| e.path())
                .filter(|p| {
                    p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with(prefix) && n.ends_with(suffix))
                })
                .collect()
        })
        .unwrap_or_default()
}

/// iceoryx2's node counter of this namespace must be ours (or root's), and whole: a file
/// another user made (or overwrote) stops every new node with "unable to generate a unique
/// node id"; one left half-written by a start that failed on a full `/dev/shm` (size below 16
/// bytes or still mode 0200, seconds old) is removed when ours, else named.
fn check_mgmt_segment(prefix: &str) -> Result<(), NodeError> {
    let euid = rustix::process::geteuid().as_raw();
    for file in shm_files(prefix, MGMT_SUFFIX) {
        let Ok(meta) = std::fs::symlink_metadata(&file) else {
            continue;
        };
        let path = file.display().to_string();
        let owner = meta.uid();
        if !meta.file_type().is_file() || (owner != euid && owner != 0) {
            return Err(NodeError::SharedFile {
                path,
                why: format!(
                    "(iceoryx2's node counter for this root) belongs to uid {owner}: another user made it, and could stop every focusd process from starting"
                ),
                fix: format!("remove it (sudo rm {}) and start again", file.display()),
            });
        }
        let half_written = meta.len() < 16 || meta.permissions().mode() & 0o777 == 0o200;
        let old = meta
            .modified()
            .ok()
            .and_then(|t| SystemTime::now().duration_since(t).ok())
            .is_some_and(|age| age > Duration::from_secs(5));
        if half_written && old {
            if owner == euid && std::fs::remove_file(&file).is_ok() {
                tracing::warn!(file = %path, "removed iceoryx2's node counter left half-written by a start that failed");
                continue;
            }
            return Err(NodeError::SharedFile {
                path,
                why: "(iceoryx2's node counter for this root) was left half-written by a start that failed".into(),
                fix: format!("remove it (sudo rm {}) and start again", file.display()),
            });
        }
    }
    Ok(())
}

/// After a node exists: iceoryx2 creates the node counter readable and writable by every
/// user; make it the owner's only (when root made it for a root directory of another user,
/// that user's).
fn tighten_mgmt_segment(prefix: &str, root: &Path) {
    let euid = rustix::process::geteuid().as_raw();
    for file in shm_files(prefix, MGMT_SUFFIX) {
        let Ok(meta) = std::fs::symlink_metadata(&file) else {
            continue;
        };
        if meta.uid() != euid || !meta.file_type().is_file() {
            continue;
        }
        if euid == 0 {
            if let Ok(r) = std::fs::metadata(root) {
                let _ = std::os::unix::fs::chown(&file, Some(r.uid()), Some(r.gid()));
            }
        }
        if meta.permissions().mode() & 0o077 != 0 {
            let _ = std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o600));
        }
    }
}

/// Bytes free in `/dev/shm` (`None` when it cannot be asked).
#[must_use]
pub fn shm_free_bytes() -> Option<u64> {
    rustix::fs::statvfs(SHM_DIR)
        .ok()
        .map(|st| st.f_bavail.saturating_mul(st.f_frsize))
}

/// Room a subscriber needs to connect: iceoryx2 writes a connection segment per publisher
/// and subscriber pair (a few KiB; with margin).
pub const CONNECT_SHM_BYTES: u64 = 1 << 20;

/// The size of the file system `st` describes if it had `needed` more bytes free than now.
fn size_needed_gib(st: &rustix::fs::StatVfs, needed: u64) -> u64 {
    let total = st.f_blocks.saturating_mul(st.f_frsize);
    let free = st.f_bavail.saturating_mul(st.f_frsize);
    total
        .saturating_sub(free)
        .saturating_add(needed)
        .div_ceil(1 << 30)
        .max(1)
}

/// Refuses to go on when `/dev/shm` has less than `needed` bytes free (iceoryx2 would die
/// with SIGBUS when a page of a segment cannot be backed). Run before the node exists.
///
/// # Errors
/// [`NodeError::NoRoom`] saying how much is needed and how to get it.
pub fn check_shm_room(cfg: &Config, needed: u64, what: &str) -> Result<(), NodeError> {
    let Ok(st) = rustix::fs::statvfs(SHM_DIR) else {
        return Ok(());
    };
    let free = st.f_bavail.saturating_mul(st.f_frsize);
    if free < needed {
        return Err(NodeError::NoRoom {
            dir: SHM_DIR,
            free_mib: free >> 20,
            need_mib: needed.div_ceil(1 << 20),
            what: what.to_owned(),
            prefix: shm_prefix(&root_dir(cfg)),
            size_gib: size_needed_gib(&st, needed),
        });
    }
    Ok(())
}

/// Backs every data segment of this deployment that this process owns with memory now
/// (`fallocate`), so that a `/dev/shm` that fills up later is an error here, at start, and
/// never a SIGBUS when a page is first written. Returns the bytes reserved.
///
/// # Errors
/// [`NodeError::NoRoom`] when `/dev/shm` cannot back them.
pub fn reserve_segments(cfg: &Config, what: &str) -> Result<u64, NodeError> {
    let prefix = shm_prefix(&root_dir(cfg));
    let euid = rustix::process::geteuid().as_raw();
    let mut total = 0;
    for file in shm_files(&prefix, ".data") {
        let Ok(f) = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(&file)
        else {
            continue;
        };
        let Ok(meta) = f.metadata() else { continue };
        if meta.uid() != euid || meta.len() == 0 {
            continue;
        }
        match rustix::fs::fallocate(&f, rustix::fs::FallocateFlags::empty(), 0, meta.len()) {
            Ok(()) => total += meta.len(),
            Err(rustix::io::Errno::NOSPC) => {
                let free = rustix::fs::statvfs(SHM_DIR)
                    .map_or(0, |st| st.f_bavail.saturating_mul(st.f_frsize));
                return Err(NodeError::NoRoom {
                    dir: SHM_DIR,
                    free_mib: free >> 20,
                    need_mib: meta.len().div_ceil(1 << 20),
                    what: format!("{what} (to back {} with memory)", file.display()),
                    prefix,
                    size_gib: rustix::fs::statvfs(SHM_DIR)
                        .map_or(1, |st| size_needed_gib(&st, meta.len())),
                });
            }
            Err(_) => {}
        }
    }
    Ok(total)
}

/// The iceoryx2 configuration for `cfg`: its root directory (created 0700 when missing, then
/// checked) and the deployment's own file prefix.
///
/// # Errors
/// [`NodeError`] when the root is unusable or untrusted.
pub fn iceoryx_config(cfg: &Config) -> Result<iceoryx2::config::Config, NodeError> {
    let mut c = iceoryx2::config::Config::default();
    let root = root_dir(cfg);
    let text = root.to_string_lossy().into_owned();
    if !root.is_absolute() {
        return Err(NodeError::BadRoot(text));
    }
    ensure_private_dir(&root).map_err(|source| NodeError::CreateRoot {
        path: text.clone(),
        source,
    })?;
    check_root(&root)?;
    let mut with_slash = text.clone();
    if !with_slash.ends_with('/') {
        with_slash.push('/');
    }
    let p = iceoryx2::prelude::Path::new(with_slash.as_bytes())
        .map_err(|_| NodeError::BadRoot(text.clone()))?;
    c.global.set_root_path(&p);
    c.global.prefix =
        FileName::new(shm_prefix(&root).as_bytes()).map_err(|_| NodeError::BadRoot(text))?;
    Ok(c)
}

fn ensure_private_dir(dir: &Path) -> std::io::Result<()> {
    use std::os::unix::fs::DirBuilderExt;
    match std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(dir)
    {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(()),
        Err(e) => Err(e),
    }
}

/// Creates this process's node named `name`, after checking the root, room for a node in
/// `/dev/shm` and the namespace's node counter, and removing the resources of dead nodes
/// (processes killed with SIGKILL leave them behind). Returns the node and how many dead nodes
/// were cleaned.
///
/// # Errors
/// [`NodeError`] naming what is wrong and the fix.
pub fn create_node(name: &str, cfg: &Config) -> Result<(Node<Ipc>, u64), NodeError> {
    let config = iceoryx_config(cfg)?;
    check_shm_room(cfg, NODE_SHM_BYTES, &format!("a node ({name})"))?;
    let root = root_dir(cfg);
    let prefix = shm_prefix(&root);
    check_mgmt_segment(&prefix)?;
    let node_name = NodeName::new(name).map_err(|e| NodeError::Create {
        name: name.to_owned(),
        detail: format!("{e:?}"),
    })?;
    let node = NodeBuilder::new()
        .name(&node_name)
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<Ipc>()
        .map_err(|e| NodeError::Create {
            name: name.to_owned(),
            detail: format!(
                "{e:?} (root {}, shared memory {SHM_DIR}/{prefix}*; {IPC_ROOT_ENV} overrides the root)",
                root.display()
            ),
        })?;
    tighten_mgmt_segment(&prefix, &root);
    let cleaned = cleanup_dead_nodes(&node);
    Ok((node, cleaned))
}

/// Removes the resources of every dead node; returns how many were removed.
#[must_use = "the count says whether anything was left behind"]
pub fn cleanup_dead_nodes(node: &Node<Ipc>) -> u64 {
    let state = node.blocking_cleanup_dead_nodes(Duration::from_millis(500));
    state.cleanups
}

/// Set once SIGTERM or SIGINT has been seen: iceoryx2 hands a signal to the first check only
/// (it swaps its flag out on read), so a process checking in two places would lose it.
static TERMINATION: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// SIGTERM or SIGINT arrived (from [`wait`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TerminationRequested;

impl std::fmt::Display for TerminationRequested {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("termination requested (SIGTERM or SIGINT)")
    }
}

impl std::error::Error for TerminationRequested {}

/// Sleeps up to `timeout` while the node's events allow; `Err` once termination was requested,
/// now or at any earlier check in this process. Every wait goes through here (or
/// [`termination_requested`]), never through `Node::wait` itself, so no check loses the
/// signal for the others.
///
/// # Errors
/// [`TerminationRequested`].
pub fn wait(node: &Node<Ipc>, timeout: Duration) -> Result<(), TerminationRequested> {
    use std::sync::atomic::Ordering;
    if TERMINATION.load(Ordering::Relaxed) {
        return Err(TerminationRequested);
    }
    if node.wait(timeout).is_err() {
        TERMINATION.store(true, Ordering::Relaxed);
        return Err(TerminationRequested);
    }
    Ok(())
}

/// Whether SIGTERM or SIGINT arrived, now or before (checks without sleeping).
#[must_use]
pub fn termination_requested(node: &Node<Ipc>) -> bool {
    wait(node, Duration::ZERO).is_err()
}

/// Builds an iceoryx2 service name.
///
/// # Errors
/// Never for names made by [`focusd_shm_schema::ServiceNames`] (they are checked there); the
/// error path exists for hand-made names.
pub fn service_name(name: &str) -> Result<ServiceName, crate::OpenError> {
    ServiceName::new(name).map_err(|e| crate::OpenError::Service {
        service: name.to_owned(),
        detail: format!("not a valid service name: {e:?}"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_root_has_its_own_file_prefix() {
        let a = shm_prefix(Path::new("/run/focusd/iceoryx2"));
        assert_eq!(a, shm_prefix(Path::new("/run/focusd/iceoryx2/")));
        assert_ne!(a, shm_prefix(Path::new("/tmp/focusd-1000")));
        assert!(
            a.starts_with("fd") && a.ends_with('_') && a.len() == 11,
            "{a}"
        );
        // FNV-1a of the empty string is its offset basis.
        assert_eq!(shm_prefix(Path::new("")), "fd811c9dc5_");
    }

    #[test]
    fn a_root_that_is_a_file_or_writable_by_everyone_is_refused() {
        let dir = std::env::temp_dir().join(format!("focusd-root-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("file");
        std::fs::write(&file, b"").unwrap();
        let e = check_root(&file).unwrap_err().to_string();
        assert!(e.contains("is not a directory"), "{e}");
        let open = dir.join("open");
        std::fs::create_dir_all(&open).unwrap();
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o777)).unwrap();
        let e = check_root(&open).unwrap_err().to_string();
        assert!(
            e.contains("writable by every user") && e.contains("chmod o-w"),
            "{e}"
        );
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o700)).unwrap();
        check_root(&open).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
