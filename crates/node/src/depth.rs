//! The depth message every depth producer (focus measures, ONNX inference) sends.

use focusd_shm_schema::{DepthHeader, DepthLayout, DepthView, ObstacleScan, ServiceNames};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;

use crate::ipc::{now_nanos, service_name, Ipc};

/// Publishes depth maps on `{prefix}/depth/{method}` and obstacle scans on
/// `{prefix}/obstacles/{method}`, notifying `{prefix}/depth/{method}/ready`.
#[derive(Debug)]
pub struct DepthPublisher {
    method: String,
    layout: DepthLayout,
    publisher: Publisher<Ipc, [u8], DepthHeader>,
    obstacles: Publisher<Ipc, ObstacleScan, ()>,
    notifier: Notifier<Ipc>,
}

fn open_err(service: &str, e: impl core::fmt::Debug) -> String {
    format!("cannot open depth service {service}: {e:?}")
}

impl DepthPublisher {
    /// Creates the services for `method` with maps of `layout`'s size.
    ///
    /// # Errors
    /// A sentence naming the service when iceoryx2 refuses (for example a second producer
    /// with the same method on the same prefix).
    pub fn new(
        node: &Node<Ipc>,
        names: &ServiceNames,
        method: &str,
        layout: DepthLayout,
    ) -> Result<Self, String> {
        let name = names.depth(method).map_err(|e| e.to_string())?;
        let (_, _, len) = layout.blocks();
        let len = usize::try_from(len).map_err(|e| e.to_string())?;
        let publisher = node
            .service_builder(&service_name(&name)?)
            .publish_subscribe::<[u8]>()
            .user_header::<DepthHeader>()
            // No payload_alignment: iceoryx2 0.10 pads each `u8` element to it.
            .max_publishers(1)
            .max_subscribers(8)
            .subscriber_max_buffer_size(2)
            .history_size(0)
            .open_or_create()
            .map_err(|e| open_err(&name, e))?
            .publisher_builder()
            .initial_max_slice_len(len)
            .allocation_strategy(AllocationStrategy::Static)
            .create()
            .map_err(|e| {
                format!("cannot publish on {name} (is another producer with method {method:?} running on this prefix?): {e:?}")
            })?;
        let obs_name = names.obstacles(method).map_err(|e| e.to_string())?;
        let obstacles = node
            .service_builder(&service_name(&obs_name)?)
            .publish_subscribe::<ObstacleScan>()
            .history_size(1)
            .subscriber_max_buffer_size(4)
            .open_or_create()
            .map_err(|e| open_err(&obs_name, e))?
            .publisher_builder()
            .create()
            .map_err(|e| open_err(&obs_name, e))?;
        let ready = names.depth_ready(method).map_err(|e| e.to_string())?;
        let notifier = node
            .service_builder(&service_name(&ready)?)
            .event()
            .open_or_create()
            .map_err(|e| open_err(&ready, e))?
            .notifier_builder()
            .create()
            .map_err(|e| open_err(&ready, e))?;
        Ok(Self {
            method: method.to_owned(),
            layout,
            publisher,
            obstacles,
            notifier,
        })
    }

    /// Loans a depth message, lets `fill` write header fields, depth and confidence straight
    /// into shared memory, then sends it and notifies listeners. Magic, layout, method and
    /// `published_nanos` are set here.
    ///
    /// # Errors
    /// A sentence when no sample can be loaned or the send fails.
    pub fn publish<F>(&self, fill: F) -> Result<(), String>
    where
        F: FnOnce(&mut DepthHeader, &mut [f32], &mut [f32]),
    {
        let (depth_ref, conf_ref, len) = self.layout.blocks();
        let len = usize::try_from(len).map_err(|e| e.to_string())?;
        let sample = self
            .publisher
            .loan_slice_uninit(len)
            .map_err(|e| format!("cannot loan a depth sample: {e:?}"))?;
        let mut sample = sample.write_from_fn(|_| 0u8);
        let mut header = DepthHeader::default();
        {
            let bytes = sample.payload_mut();
            let (d, c) = bytes.split_at_mut(usize::try_from(conf_ref.offset).unwrap_or(0));
            let d_len = usize::try_from(depth_ref.length).unwrap_or(0);
            let depth: &mut [f32] = bytemuck::try_cast_slice_mut(&mut d[..d_len])
                .map_err(|e| format!("depth block misaligned: {e:?}"))?;
            let conf: &mut [f32] = bytemuck::try_cast_slice_mut(&mut c[..d_len])
                .map_err(|e| format!("confidence block misaligned: {e:?}"))?;
            fill(&mut header, depth, conf);
        }
        self.layout.write_into(&mut header, &self.method);
        header.published_nanos = now_nanos();
        *sample.user_header_mut() = header;
        sample
            .send()
            .map_err(|e| format!("cannot send a depth map: {e:?}"))?;
        let _ = self.notifier.notify();
        Ok(())
    }

    /// Sends an obstacle scan.
    ///
    /// # Errors
    /// A sentence when the send fails.
    pub fn publish_obstacles(&self, mut scan: ObstacleScan) -> Result<(), String> {
        scan.method = focusd_shm_schema::fixed_str(&self.method);
        scan.published_nanos = now_nanos();
        self.obstacles
            .send_copy(scan)
            .map(|_| ())
            .map_err(|e| format!("cannot send an obstacle scan: {e:?}"))
    }
}

/// Receives depth maps of one method (used by tests, `focusctl` and robot-side readers).
#[derive(Debug)]
pub struct DepthSubscriber {
    subscriber: Subscriber<Ipc, [u8], DepthHeader>,
    listener: Listener<Ipc>,
}

impl DepthSubscriber {
    /// Opens `{prefix}/depth/{method}`; fails while no producer has created it.
    ///
    /// # Errors
    /// A sentence naming the service.
    pub fn open(node: &Node<Ipc>, names: &ServiceNames, method: &str) -> Result<Self, String> {
        let name = names.depth(method).map_err(|e| e.to_string())?;
        let subscriber = node
            .service_builder(&service_name(&name)?)
            .publish_subscribe::<[u8]>()
            .user_header::<DepthHeader>()
            .open()
            .map_err(|e| open_err(&name, e))?
            .subscriber_builder()
            .create()
            .map_err(|e| open_err(&name, e))?;
        let ready = names.depth_ready(method).map_err(|e| e.to_string())?;
        let listener = node
            .service_builder(&service_name(&ready)?)
            .event()
            .open_or_create()
            .map_err(|e| open_err(&ready, e))?
            .listener_builder()
            .create()
            .map_err(|e| open_err(&ready, e))?;
        Ok(Self {
            subscriber,
            listener,
        })
    }

    /// Waits up to `timeout` for the next depth map; validates it.
    ///
    /// # Errors
    /// A sentence when the message is malformed or iceoryx2 fails.
    pub fn next(
        &self,
        timeout: core::time::Duration,
    ) -> Result<Option<Sample<Ipc, [u8], DepthHeader>>, String> {
        let mut s = self.subscriber.receive().map_err(|e| format!("{e:?}"))?;
        if s.is_none() && !timeout.is_zero() {
            // iceoryx2 0.10 treats a zero timeout as "wait forever": only wait for real ones.
            let _ = self.listener.timed_wait(|_| {}, timeout);
            s = self.subscriber.receive().map_err(|e| format!("{e:?}"))?;
        }
        if let Some(sample) = &s {
            DepthView::new(sample.user_header(), sample.payload()).map_err(|e| e.to_string())?;
        }
        Ok(s)
    }
}
