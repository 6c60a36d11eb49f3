//! The depth message every depth producer (focus measures, ONNX inference, registered depth
//! sensor) sends, with its obstacle scan.

use focusd_core::clock::monotonic_nanos;
use focusd_core::depthmap::ObstacleBands;
use focusd_shm_schema::{
    DepthHeader, DepthLayout, DepthMut, DepthView, ObstacleScan, ServiceNames,
};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;

use crate::error::detail;
use crate::ipc::{service_name, Ipc};
use crate::{OpenError, ReceiveError, SendError};

/// Publishes depth maps on `{prefix}/depth/{method}` and obstacle scans on
/// `{prefix}/obstacles/{method}`, notifying `{prefix}/depth/{method}/ready`.
#[derive(Debug)]
pub struct DepthPublisher {
    method: String,
    service: String,
    layout: DepthLayout,
    publisher: Publisher<Ipc, [u8], DepthHeader>,
    obstacles: Publisher<Ipc, ObstacleScan, ()>,
    notifier: Notifier<Ipc>,
    zeros: Vec<u8>,
}

pub(crate) fn service_err(service: &str) -> impl FnOnce(&dyn core::fmt::Debug) -> OpenError + '_ {
    move |e| OpenError::Service {
        service: service.to_owned(),
        detail: format!("{e:?}"),
    }
}

pub(crate) fn port_err<'a>(
    role: &'static str,
    service: &'a str,
    hint: &'static str,
) -> impl FnOnce(&dyn core::fmt::Debug) -> OpenError + 'a {
    move |e| OpenError::Port {
        role,
        service: service.to_owned(),
        detail: format!("{e:?}"),
        hint,
    }
}

/// An event service's listener (readers) on `name`.
pub(crate) fn listener(node: &Node<Ipc>, name: &str) -> Result<Listener<Ipc>, OpenError> {
    node.service_builder(&service_name(name)?)
        .event()
        .open_or_create()
        .map_err(|e| service_err(name)(&e))?
        .listener_builder()
        .create()
        .map_err(|e| port_err("listen on", name, "")(&e))
}

/// A subscriber to the existing `[u8]` service `name` with user header `H` (a depth map's, a
/// sample's).
pub(crate) fn subscriber<H: core::fmt::Debug + iceoryx2::prelude::ZeroCopySend>(
    node: &Node<Ipc>,
    name: &str,
) -> Result<Subscriber<Ipc, [u8], H>, OpenError> {
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<[u8]>()
        .user_header::<H>()
        .open()
        .map_err(|e| service_err(name)(&e))?
        .subscriber_builder()
        .create()
        .map_err(|e| port_err("subscribe to", name, "")(&e))
}

/// The next message of `subscriber`, waiting up to `timeout` on `listener` when none is
/// queued (unvalidated: the caller validates its own message type).
pub(crate) fn receive<H: core::fmt::Debug + iceoryx2::prelude::ZeroCopySend>(
    subscriber: &Subscriber<Ipc, [u8], H>,
    listener: &Listener<Ipc>,
    timeout: core::time::Duration,
    service: &str,
) -> Result<Option<Sample<Ipc, [u8], H>>, ReceiveError> {
    let ipc = |e| ReceiveError::Ipc {
        service: service.to_owned(),
        detail: detail(e),
    };
    let mut s = subscriber.receive().map_err(ipc)?;
    if s.is_none() && !timeout.is_zero() {
        // iceoryx2 0.10 treats a zero timeout as "wait forever": only wait for real ones.
        let _ = listener.timed_wait(|_| {}, timeout);
        s = subscriber.receive().map_err(ipc)?;
    }
    Ok(s)
}

/// Subscribers a depth service admits.
const DEPTH_SUBSCRIBERS: usize = 8;
/// Depth maps queued per subscriber.
const DEPTH_BUFFER: usize = 2;
/// Depth maps each subscriber may hold at once.
const DEPTH_BORROWED: usize = 2;
/// Chunks the depth service's data segment holds: every subscriber's queue and borrowed maps,
/// the publisher's loans (iceoryx2's default of 2) and one being written.
const DEPTH_CHUNKS: u64 = (DEPTH_SUBSCRIBERS * (DEPTH_BUFFER + DEPTH_BORROWED) + 2 + 1) as u64;

impl DepthPublisher {
    /// Bytes of `/dev/shm` a depth service of `layout` needs: its services' bookkeeping and
    /// every chunk of its data segment (each a map, its header and padding), which
    /// `reserve_segments` backs with memory once the service exists.
    #[must_use]
    pub fn shm_bytes_needed(layout: DepthLayout) -> u64 {
        let (_, _, len) = layout.blocks();
        let per_chunk = len + std::mem::size_of::<DepthHeader>() as u64 + 2 * 64 + 256;
        crate::ipc::NODE_SHM_BYTES + DEPTH_CHUNKS * per_chunk
    }

    /// Creates the services for `method` with maps of `layout`'s size.
    ///
    /// # Errors
    /// [`OpenError`] naming the service when iceoryx2 refuses (for example a second producer
    /// with the same method on the same prefix).
    pub fn new(
        node: &Node<Ipc>,
        names: &ServiceNames,
        method: &str,
        layout: DepthLayout,
    ) -> Result<Self, OpenError> {
        let name = names.depth(method)?;
        let (_, _, len) = layout.blocks();
        let len = usize::try_from(len).map_err(|e| service_err(&name)(&e))?;
        let publisher = node
            .service_builder(&service_name(&name)?)
            .publish_subscribe::<[u8]>()
            .user_header::<DepthHeader>()
            // No payload_alignment: iceoryx2 0.10 pads each `u8` element to it.
            .max_publishers(1)
            .max_subscribers(DEPTH_SUBSCRIBERS)
            .subscriber_max_buffer_size(DEPTH_BUFFER)
            .subscriber_max_borrowed_samples(DEPTH_BORROWED)
            .history_size(0)
            .open_or_create()
            .map_err(|e| service_err(&name)(&e))?
            .publisher_builder()
            .initial_max_slice_len(len)
            .allocation_strategy(AllocationStrategy::Static)
            .create()
            .map_err(|e| {
                port_err(
                    "publish on",
                    &name,
                    "; is another producer with the same method running on this prefix?",
                )(&e)
            })?;
        let obs_name = names.obstacles(method)?;
        let obstacles = node
            .service_builder(&service_name(&obs_name)?)
            .publish_subscribe::<ObstacleScan>()
            .history_size(1)
            .subscriber_max_buffer_size(4)
            .open_or_create()
            .map_err(|e| service_err(&obs_name)(&e))?
            .publisher_builder()
            .create()
            .map_err(|e| port_err("publish on", &obs_name, "")(&e))?;
        let ready = names.depth_ready(method)?;
        let notifier = node
            .service_builder(&service_name(&ready)?)
            .event()
            .open_or_create()
            .map_err(|e| service_err(&ready)(&e))?
            .notifier_builder()
            .create()
            .map_err(|e| port_err("notify on", &ready, "")(&e))?;
        Ok(Self {
            method: method.to_owned(),
            service: name,
            layout,
            publisher,
            obstacles,
            notifier,
            zeros: vec![0; len],
        })
    }

    /// The depth map size this publisher sends.
    #[must_use]
    pub fn layout(&self) -> DepthLayout {
        self.layout
    }

    /// Loans a depth message, lets `fill` write header fields, depth and confidence straight
    /// into shared memory, then sends it and notifies listeners. Magic, layout, method and
    /// `published_nanos` are set here; the blocks start zeroed (invalid, confidence 0).
    ///
    /// # Errors
    /// [`SendError`] when no sample can be loaned or the send fails.
    pub fn publish<F>(&self, fill: F) -> Result<(), SendError>
    where
        F: FnOnce(&mut DepthHeader, &mut [f32], &mut [f32]),
    {
        let sample = self
            .publisher
            .loan_slice_uninit(self.zeros.len())
            .map_err(|e| SendError::Loan {
                service: self.service.clone(),
                detail: detail(e),
            })?;
        let mut sample = sample.write_from_slice(&self.zeros);
        let mut header = DepthHeader::default();
        self.layout.write_into(&mut header, &self.method);
        {
            let mut msg = DepthMut::new(&mut header, sample.payload_mut()).map_err(|source| {
                SendError::Layout {
                    service: self.service.clone(),
                    source,
                }
            })?;
            let (h, depth, confidence) = msg.parts_mut();
            fill(h, depth, confidence);
        }
        // Whatever `fill` wrote, the layout stays the one the blocks were written in.
        self.layout.write_into(&mut header, &self.method);
        header.published_nanos = monotonic_nanos();
        *sample.user_header_mut() = header;
        sample.send().map_err(|e| SendError::Send {
            service: self.service.clone(),
            detail: detail(e),
        })?;
        // A failed wake-up only delays readers until their timeout; the map is delivered.
        let _ = self.notifier.notify();
        Ok(())
    }

    /// Sends the obstacle scan of the depth map computed from stack `source_sequence`.
    ///
    /// # Errors
    /// [`SendError::Send`] when the send fails.
    pub fn publish_obstacles(
        &self,
        source_sequence: u64,
        bands: &ObstacleBands,
    ) -> Result<(), SendError> {
        let mut scan = ObstacleScan::from_bands(source_sequence, bands);
        scan.method = focusd_shm_schema::fixed_str(&self.method);
        scan.published_nanos = monotonic_nanos();
        self.obstacles
            .send_copy(scan)
            .map_err(|e| SendError::Send {
                service: format!("the obstacle service of {}", self.method),
                detail: detail(e),
            })?;
        // Readers of the scan wait on the same event as readers of the map.
        let _ = self.notifier.notify();
        Ok(())
    }
}

/// Receives depth maps of one method (used by tests, `focusctl` and robot-side readers).
#[derive(Debug)]
pub struct DepthSubscriber {
    service: String,
    subscriber: Subscriber<Ipc, [u8], DepthHeader>,
    listener: Listener<Ipc>,
}

impl DepthSubscriber {
    /// Opens `{prefix}/depth/{method}`; fails while no producer has created it.
    ///
    /// # Errors
    /// [`OpenError`] naming the service.
    pub fn open(node: &Node<Ipc>, names: &ServiceNames, method: &str) -> Result<Self, OpenError> {
        let name = names.depth(method)?;
        let subscriber = subscriber(node, &name)?;
        let listener = listener(node, &names.depth_ready(method)?)?;
        Ok(Self {
            service: name,
            subscriber,
            listener,
        })
    }

    /// Waits up to `timeout` for the next depth map; validates it.
    ///
    /// # Errors
    /// [`ReceiveError`] when the message is malformed or iceoryx2 fails.
    pub fn next(
        &self,
        timeout: core::time::Duration,
    ) -> Result<Option<Sample<Ipc, [u8], DepthHeader>>, ReceiveError> {
        let s = receive(&self.subscriber, &self.listener, timeout, &self.service)?;
        if let Some(sample) = &s {
            DepthView::new(sample.user_header(), sample.payload()).map_err(|source| {
                ReceiveError::Malformed {
                    service: self.service.clone(),
                    source,
                }
            })?;
        }
        Ok(s)
    }
}

/// Receives the obstacle scans of one method (`{prefix}/obstacles/{method}`), validated.
/// Each scan also wakes the method's depth listener, so a reader of both waits on
/// [`DepthSubscriber::next`] and then drains this one.
#[derive(Debug)]
pub struct ObstacleSubscriber {
    service: String,
    subscriber: Subscriber<Ipc, ObstacleScan, ()>,
}

impl ObstacleSubscriber {
    /// Opens `{prefix}/obstacles/{method}`; fails while no producer has created it.
    ///
    /// # Errors
    /// [`OpenError`] naming the service.
    pub fn open(node: &Node<Ipc>, names: &ServiceNames, method: &str) -> Result<Self, OpenError> {
        let name = names.obstacles(method)?;
        let subscriber = node
            .service_builder(&service_name(&name)?)
            .publish_subscribe::<ObstacleScan>()
            .open()
            .map_err(|e| service_err(&name)(&e))?
            .subscriber_builder()
            .create()
            .map_err(|e| port_err("subscribe to", &name, "")(&e))?;
        Ok(Self {
            service: name,
            subscriber,
        })
    }

    /// The next queued scan, without waiting.
    ///
    /// # Errors
    /// [`ReceiveError::MalformedScan`] for a scan of another version or too many bands (it is
    /// dropped), [`ReceiveError::Ipc`] when iceoryx2 fails.
    pub fn try_next(&self) -> Result<Option<ObstacleScan>, ReceiveError> {
        let Some(s) = self.subscriber.receive().map_err(|e| ReceiveError::Ipc {
            service: self.service.clone(),
            detail: detail(e),
        })?
        else {
            return Ok(None);
        };
        let scan = *s.payload();
        if !scan.is_valid() {
            return Err(ReceiveError::MalformedScan {
                service: self.service.clone(),
                magic: scan.magic,
                layout_version: scan.layout_version,
                band_count: scan.band_count,
                supported: focusd_shm_schema::LAYOUT_VERSION,
                max_bands: focusd_shm_schema::MAX_BANDS,
            });
        }
        Ok(Some(scan))
    }
}
