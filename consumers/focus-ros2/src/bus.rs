//! The ROS 2 middleware the bridge publishes on: DDS (`RustDDS`; what a stock Jazzy or Humble
//! robot speaks) or, built with feature `zenoh`, Zenoh (`rmw_zenoh`'s key expressions; the
//! session is configured as `rmw_zenoh` does, from `ZENOH_SESSION_CONFIG_URI` and
//! `ZENOH_CONFIG_OVERRIDE`).

use anyhow::anyhow;
use focus_ros2::convert;
use focus_ros2::msg::RosType;
use focusd_core::config::{Middleware, Reliability, Ros2Config};
use focusd_node::process::{Exit, Failure, OrExit};
use ros2_client::qos::{Durability, History, QosProfile, WhenFull};
use ros2_client::{MessageTypeName, Name, NodeName, NodeOptions};
use serde::Serialize;

/// A publisher of `M` on either middleware.
pub enum Outlet<M: Serialize> {
    /// DDS.
    Dds(ros2_client::dds::Publisher<M>),
    /// Zenoh.
    #[cfg(feature = "zenoh")]
    Zenoh(ros2_client::zenoh::Publisher<M>),
}

impl<M: Serialize> Outlet<M> {
    /// Sends `msg`.
    ///
    /// # Errors
    /// The middleware's reason (a reliable subscriber's full queue, say).
    pub fn publish(&self, msg: M) -> Result<(), String> {
        match self {
            Self::Dds(p) => p.publish(msg).map_err(|e| e.to_string()),
            #[cfg(feature = "zenoh")]
            Self::Zenoh(p) => p.publish(msg).map_err(|e| e.to_string()),
        }
    }
}

/// Boxed: the two backends' nodes differ in size by a kilobyte.
enum Node {
    Dds(Box<ros2_client::dds::Node>),
    #[cfg(feature = "zenoh")]
    Zenoh(Box<ros2_client::zenoh::Node>),
}

/// One ROS 2 node and the quality of service of its data topics.
pub struct Bus {
    node: Node,
    qos: QosProfile,
    namespace: String,
}

fn join_failure(cfg: &Ros2Config, what: &str, e: &dyn std::fmt::Debug) -> Failure {
    Failure::new(
        Exit::Runtime,
        anyhow!(
            "cannot join {what} domain {}: {e:?}; the host needs a network interface with \
             multicast (loopback with `ip link set lo multicast on` will do for one machine)",
            cfg.domain_id
        ),
    )
}

impl Bus {
    /// Joins the configured middleware and domain as node `[ros2] node-name`.
    ///
    /// # Errors
    /// [`Exit::Config`] for `middleware = "zenoh"` in a build without it or a bad name,
    /// [`Exit::Runtime`] when the middleware cannot start.
    pub fn open(cfg: &Ros2Config) -> Result<Self, Failure> {
        let name = NodeName::new(&cfg.namespace, &cfg.node_name)
            .map_err(|e| anyhow!("ros2.node-name / ros2.namespace: {e:?}"))
            .or_exit(Exit::Config)?;
        let options = NodeOptions::new().enable_rosout(false);
        let node = match cfg.middleware {
            Middleware::Dds => {
                let opts = ros2_client::dds::ContextOptions::new().domain_id(cfg.domain_id);
                let context = ros2_client::dds::Context::with_options(opts)
                    .map_err(|e| join_failure(cfg, "DDS", &e))?;
                Node::Dds(Box::new(
                    context
                        .new_node(name, options)
                        .map_err(|e| anyhow!("cannot create the ROS 2 node: {e:?}"))
                        .or_exit(Exit::Runtime)?,
                ))
            }
            #[cfg(feature = "zenoh")]
            Middleware::Zenoh => {
                let opts = ros2_client::zenoh::ContextOptions::new().domain_id(cfg.domain_id);
                let context = ros2_client::zenoh::Context::with_options(opts)
                    .map_err(|e| join_failure(cfg, "Zenoh", &e))?;
                Node::Zenoh(Box::new(
                    context
                        .new_node(name, options)
                        .map_err(|e| anyhow!("cannot create the ROS 2 node: {e:?}"))
                        .or_exit(Exit::Runtime)?,
                ))
            }
            #[cfg(not(feature = "zenoh"))]
            Middleware::Zenoh => {
                return Err(Failure::new(
                    Exit::Config,
                    anyhow!(
                        "ros2.middleware is \"zenoh\", but focus-ros2 was built without feature \
                         `zenoh`: rebuild with `cargo build --release -p focus-ros2 --features \
                         zenoh`, or use middleware = \"dds\""
                    ),
                ))
            }
        };
        // History 1: a late message is worth less than the next one. A full reliable queue
        // fails the write at once (counted) instead of stalling the bridge.
        let reliability = match cfg.reliability {
            Reliability::Reliable => ros2_client::qos::Reliability::Reliable {
                when_full: WhenFull::Fail,
            },
            Reliability::BestEffort => ros2_client::qos::Reliability::BestEffort,
        };
        let qos = QosProfile::publisher_default()
            .reliability(reliability)
            .durability(Durability::Volatile)
            .history(History::KeepLast { depth: 1 });
        Ok(Self {
            node,
            qos,
            namespace: cfg.namespace.clone(),
        })
    }

    /// The quality of service of the data topics.
    pub fn qos(&self) -> &QosProfile {
        &self.qos
    }

    /// A publisher of `M` on `topic` (resolved under the namespace) with `qos`.
    ///
    /// # Errors
    /// [`Exit::Config`] for a name the middleware refuses, [`Exit::Runtime`] when it cannot
    /// create the publisher.
    pub fn publisher<M: Serialize + RosType>(
        &mut self,
        topic: &str,
        qos: &QosProfile,
    ) -> Result<Outlet<M>, Failure> {
        let name = Name::parse(&convert::resolve_topic(&self.namespace, topic))
            .map_err(|e| anyhow!("topic `{topic}`: {e:?}"))
            .or_exit(Exit::Config)?;
        let type_name = MessageTypeName::new(M::PACKAGE, M::NAME);
        let failed = |e: &dyn std::fmt::Debug| anyhow!("cannot publish on `{topic}`: {e:?}");
        match &mut self.node {
            Node::Dds(node) => {
                let t = node
                    .create_topic(&name, type_name, qos)
                    .map_err(|e| failed(&e))
                    .or_exit(Exit::Runtime)?;
                node.create_publisher::<M>(&t, None)
                    .map(Outlet::Dds)
                    .map_err(|e| failed(&e))
                    .or_exit(Exit::Runtime)
            }
            #[cfg(feature = "zenoh")]
            Node::Zenoh(node) => {
                let t = node.create_topic(&name, type_name, qos);
                node.create_publisher::<M>(&t, None)
                    .map(Outlet::Zenoh)
                    .map_err(|e| failed(&e))
                    .or_exit(Exit::Runtime)
            }
        }
    }
}
