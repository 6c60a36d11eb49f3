//! Registered samples on `{prefix}/sample` (`focus-register` publishes, dataset writers and
//! trainers read), notified on `{prefix}/sample/ready`.

use focusd_core::clock::monotonic_nanos;
use focusd_shm_schema::{SampleHeader, SampleLayout, SampleMut, SampleView, ServiceNames};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;

use crate::depth::{listener, port_err, receive, service_err, subscriber};
use crate::error::detail;
use crate::ipc::{service_name, Ipc};
use crate::{OpenError, ReceiveError, SendError};

/// Subscribers the sample service admits.
const SUBSCRIBERS: usize = 4;
/// Samples queued per subscriber (a dataset writer keeps up or counts the gap).
const BUFFER: usize = 4;
/// Samples each subscriber may hold at once.
const BORROWED: usize = 2;
/// Chunks of the data segment: every queue and borrowed sample, the loans and one in writing.
const CHUNKS: u64 = (SUBSCRIBERS * (BUFFER + BORROWED) + 2 + 1) as u64;

/// Publishes registered samples.
#[derive(Debug)]
pub struct SamplePublisher {
    service: String,
    layout: SampleLayout,
    publisher: Publisher<Ipc, [u8], SampleHeader>,
    notifier: Notifier<Ipc>,
    zeros: Vec<u8>,
}

impl SamplePublisher {
    /// Bytes of `/dev/shm` a sample service of `layout` needs (bookkeeping and every chunk).
    ///
    /// # Errors
    /// When the layout is out of range.
    pub fn shm_bytes_needed(layout: SampleLayout) -> Result<u64, focusd_shm_schema::SampleError> {
        let len = layout.blocks()?.payload_len;
        let per_chunk = len + std::mem::size_of::<SampleHeader>() as u64 + 2 * 64 + 256;
        Ok(crate::ipc::NODE_SHM_BYTES + CHUNKS * per_chunk)
    }

    /// Creates `{prefix}/sample` for samples of `layout`.
    ///
    /// # Errors
    /// [`OpenError`] naming the service (a second `focus-register` on the prefix, a layout out
    /// of range).
    pub fn new(
        node: &Node<Ipc>,
        names: &ServiceNames,
        layout: SampleLayout,
    ) -> Result<Self, OpenError> {
        let name = names.sample();
        let len = layout
            .blocks()
            .map_err(|e| service_err(&name)(&e))?
            .payload_len;
        let len = usize::try_from(len).map_err(|e| service_err(&name)(&e))?;
        let publisher = node
            .service_builder(&service_name(&name)?)
            .publish_subscribe::<[u8]>()
            .user_header::<SampleHeader>()
            // No payload_alignment: iceoryx2 0.10 pads each `u8` element to it.
            .max_publishers(1)
            .max_subscribers(SUBSCRIBERS)
            .subscriber_max_buffer_size(BUFFER)
            .subscriber_max_borrowed_samples(BORROWED)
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
                    "; is another focus-register running on this prefix?",
                )(&e)
            })?;
        let ready = names.sample_ready();
        let notifier = node
            .service_builder(&service_name(&ready)?)
            .event()
            .open_or_create()
            .map_err(|e| service_err(&ready)(&e))?
            .notifier_builder()
            .create()
            .map_err(|e| port_err("notify on", &ready, "")(&e))?;
        Ok(Self {
            service: name,
            layout,
            publisher,
            notifier,
            zeros: vec![0; len],
        })
    }

    /// The sample geometry.
    #[must_use]
    pub fn layout(&self) -> SampleLayout {
        self.layout
    }

    /// Loans a sample, lets `fill` write the header fields and every block straight into
    /// shared memory, then sends it and notifies. Magic, layout and `published_nanos` are set
    /// here; blocks start zeroed (depth invalid, mask 0).
    ///
    /// # Errors
    /// [`SendError`] when no sample can be loaned or the send fails.
    pub fn publish<F>(&self, fill: F) -> Result<(), SendError>
    where
        F: FnOnce(&mut SampleHeader, SampleMut<'_>),
    {
        let sample = self
            .publisher
            .loan_slice_uninit(self.zeros.len())
            .map_err(|e| SendError::Loan {
                service: self.service.clone(),
                detail: detail(e),
            })?;
        let mut sample = sample.write_from_slice(&self.zeros);
        let layout_err = |source| SendError::SampleLayout {
            service: self.service.clone(),
            source,
        };
        let mut header = SampleHeader::default();
        self.layout.write_into(&mut header).map_err(layout_err)?;
        let blocks = SampleMut::new(&header, sample.payload_mut()).map_err(layout_err)?;
        fill(&mut header, blocks);
        // Whatever `fill` wrote, the layout stays the one the blocks were written in.
        self.layout.write_into(&mut header).map_err(layout_err)?;
        header.published_nanos = monotonic_nanos();
        header.validate(self.zeros.len()).map_err(layout_err)?;
        *sample.user_header_mut() = header;
        sample.send().map_err(|e| SendError::Send {
            service: self.service.clone(),
            detail: detail(e),
        })?;
        let _ = self.notifier.notify();
        Ok(())
    }
}

/// Receives registered samples.
#[derive(Debug)]
pub struct SampleSubscriber {
    service: String,
    subscriber: Subscriber<Ipc, [u8], SampleHeader>,
    listener: Listener<Ipc>,
}

impl SampleSubscriber {
    /// Opens `{prefix}/sample`; fails while `focus-register` has not created it.
    ///
    /// # Errors
    /// [`OpenError`] naming the service.
    pub fn open(node: &Node<Ipc>, names: &ServiceNames) -> Result<Self, OpenError> {
        let name = names.sample();
        let subscriber = subscriber(node, &name)?;
        let listener = listener(node, &names.sample_ready())?;
        Ok(Self {
            service: name,
            subscriber,
            listener,
        })
    }

    /// Waits up to `timeout` for the next sample; validates it.
    ///
    /// # Errors
    /// [`ReceiveError`] when the message is malformed or iceoryx2 fails.
    pub fn next(
        &self,
        timeout: core::time::Duration,
    ) -> Result<Option<Sample<Ipc, [u8], SampleHeader>>, ReceiveError> {
        let s = receive(&self.subscriber, &self.listener, timeout, &self.service)?;
        if let Some(sample) = &s {
            SampleView::new(sample.user_header(), sample.payload()).map_err(|source| {
                ReceiveError::MalformedSample {
                    service: self.service.clone(),
                    source,
                }
            })?;
        }
        Ok(s)
    }
}
