//! Node setup shared by every focusd process.

use std::path::Path;
use std::time::Duration;

use focusd_core::config::Config;
use iceoryx2::prelude::*;

/// The service type every focusd process uses (inter-process, single-threaded ports).
pub type Ipc = ipc::Service;

/// A node of that service type.
pub type IpcNode = Node<Ipc>;

/// Why a node could not be created.
#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    /// The root directory is not a usable path.
    #[error("iceoryx2 root directory {0:?} is not a valid absolute path; set publish.ipc-root (or FOCUSD_IPC_ROOT) to an absolute directory such as /run/focusd/iceoryx2")]
    BadRoot(String),
    /// The root directory could not be created.
    #[error("cannot create iceoryx2 root directory {path}: {source}; create it (mode 0700, owned by the focusd user) or point publish.ipc-root elsewhere")]
    CreateRoot {
        /// The directory.
        path: String,
        /// Why.
        source: std::io::Error,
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

/// The iceoryx2 configuration for `cfg` (its root directory).
///
/// # Errors
/// [`NodeError`] when the root is unusable.
pub fn iceoryx_config(cfg: &Config) -> Result<iceoryx2::config::Config, NodeError> {
    let mut c = iceoryx2::config::Config::default();
    if let Some(root) = cfg.ipc_root() {
        let text = root.to_string_lossy().into_owned();
        if !root.is_absolute() {
            return Err(NodeError::BadRoot(text));
        }
        ensure_private_dir(&root).map_err(|source| NodeError::CreateRoot {
            path: text.clone(),
            source,
        })?;
        let mut with_slash = text.clone();
        if !with_slash.ends_with('/') {
            with_slash.push('/');
        }
        let p = iceoryx2::prelude::Path::new(with_slash.as_bytes())
            .map_err(|_| NodeError::BadRoot(text))?;
        c.global.set_root_path(&p);
    }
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

/// Creates this process's node named `name`, after removing the resources of dead nodes
/// (processes killed with SIGKILL leave them behind). Returns the node and how many dead nodes
/// were cleaned.
///
/// # Errors
/// [`NodeError`] when iceoryx2 refuses.
pub fn create_node(name: &str, cfg: &Config) -> Result<(Node<Ipc>, u64), NodeError> {
    let config = iceoryx_config(cfg)?;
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
            detail: format!("{e:?}"),
        })?;
    let cleaned = cleanup_dead_nodes(&node);
    Ok((node, cleaned))
}

/// Removes the resources of every dead node; returns how many were removed.
#[must_use = "the count says whether anything was left behind"]
pub fn cleanup_dead_nodes(node: &Node<Ipc>) -> u64 {
    let state = node.blocking_cleanup_dead_nodes(Duration::from_millis(500));
    state.cleanups
}

/// Whether SIGTERM or SIGINT arrived (checks without sleeping).
#[must_use]
pub fn termination_requested(node: &Node<Ipc>) -> bool {
    node.wait(Duration::ZERO).is_err()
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
