//! The stack service: sized deliberately, checked against /dev/shm before creation, one
//! publisher per prefix, and an event so consumers block instead of spinning; beside it, in
//! sweep mode, the slice service (each slice as it is captured) and the event after every
//! slice and stack.

use anyhow::{bail, Context, Result};
use focusd_core::config::{Config, PublishConfig, SweepMode};
use focusd_node::ipc::{check_shm_room, service_name, Ipc, NODE_SHM_BYTES};
use focusd_shm_schema::{
    ServiceNames, SliceMeta, StackHeader, StackLayout, FLAG_INTRINSICS, FLAG_LENS,
    PAYLOAD_ALIGNMENT,
};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use iceoryx2::sample_mut::SampleMut;

/// Shared-memory chunks iceoryx2 preallocates for the publisher, as it computes them:
/// every subscriber's buffer and borrowed samples, the history, and our one loan.
#[must_use]
pub fn chunk_count(p: &PublishConfig) -> usize {
    p.max_subscribers * (p.subscriber_buffer + p.subscriber_borrowed) + 1
}

/// Bytes of /dev/shm the stack service will need.
#[must_use]
pub fn shm_bytes_needed(p: &PublishConfig, payload_len: u64) -> u64 {
    // Each chunk also holds iceoryx2's header and our user header, padded to the alignment.
    let per_chunk = payload_len
        + u64::try_from(std::mem::size_of::<StackHeader>()).unwrap_or(0)
        + 2 * PAYLOAD_ALIGNMENT as u64
        + 256;
    u64::try_from(chunk_count(p)).unwrap_or(u64::MAX) * per_chunk
}

/// Whether the daemon publishes slices ahead of their stack: `publish.slices` in sweep mode.
#[must_use]
pub fn publishes_slices(cfg: &Config) -> bool {
    cfg.publish.slices && cfg.sweep.mode == SweepMode::Sweep
}

/// The layout of one slice message: the stack's slices, one of them, nothing else.
#[must_use]
pub fn slice_layout(stack: &StackLayout) -> StackLayout {
    StackLayout {
        slice_count: 1,
        depth_size: None,
        ground_truth: false,
        ..*stack
    }
}

/// Refuses to start when /dev/shm cannot hold the stack service of `layout` (and the slice
/// service beside it) and this process's node (iceoryx2 would die later with SIGBUS when a
/// page cannot be backed). Run before any iceoryx2 node exists.
///
/// # Errors
/// A message saying how much is needed and how to get it.
pub fn check_room(cfg: &Config, layout: &StackLayout) -> Result<()> {
    let p = &cfg.publish;
    let payload_len = layout.payload_len().context("stack geometry")?;
    let mut needed = shm_bytes_needed(p, payload_len) + NODE_SHM_BYTES;
    let mut also = "";
    if publishes_slices(cfg) {
        let slice_len = slice_layout(layout)
            .payload_len()
            .context("slice geometry")?;
        needed += shm_bytes_needed(p, slice_len);
        also = ", and as many of one slice (publish.slices = false saves them)";
    }
    let what = format!(
        "the stack service ({} chunks of one {} MiB stack: publish.max-subscribers={} × \
         (subscriber-buffer={} + subscriber-borrowed={}) + 1{also}; lower those keys, \
         sweep.slices or the frame size)",
        chunk_count(p),
        payload_len.div_ceil(1 << 20),
        p.max_subscribers,
        p.subscriber_buffer,
        p.subscriber_borrowed,
    );
    check_shm_room(cfg, needed, &what)?;
    Ok(())
}

/// Publisher of focal stacks plus the ready event.
#[derive(Debug)]
pub struct StackPublisher {
    publisher: Publisher<Ipc, [u8], StackHeader>,
    notifier: Notifier<Ipc>,
    /// `{prefix}/slice/ready`: after every slice and every stack.
    any_notifier: Notifier<Ipc>,
    slices: Option<SlicePublisher>,
    payload_len: usize,
    /// One payload of zeros to initialise loans from: a `memcpy` (from never-touched, hence
    /// shared zero, pages) instead of a per-byte closure, which an unoptimised (debug) build
    /// runs byte by byte.
    zeros: Vec<u8>,
}

/// A publisher of `[u8]` payloads with a [`StackHeader`] on `service`, sized by `p`.
fn open_publisher(
    node: &Node<Ipc>,
    service: &str,
    payload_len: usize,
    p: &PublishConfig,
    prefix: &str,
) -> Result<Publisher<Ipc, [u8], StackHeader>> {
    let svc = node
        .service_builder(&service_name(service)?)
        .publish_subscribe::<[u8]>()
        .user_header::<StackHeader>()
        // No `payload_alignment`: for a `[u8]` payload iceoryx2 0.10 pads every element to
        // it (64× the memory). The payload follows the 8-byte aligned headers, which is
        // all the f32 blocks need; `loan_zeroed` checks it.
        .max_publishers(1)
        .max_subscribers(p.max_subscribers)
        .subscriber_max_buffer_size(p.subscriber_buffer)
        .subscriber_max_borrowed_samples(p.subscriber_borrowed)
        .history_size(0)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| {
            anyhow::anyhow!(
                "cannot create or open service {service}: {e:?}; if consumers from an older \
                 configuration still hold it, restart them or use another publish.prefix"
            )
        })?;
    svc.publisher_builder()
        .initial_max_slice_len(payload_len)
        .allocation_strategy(AllocationStrategy::Static)
        .max_loaned_samples(1)
        .create()
        .map_err(|e| {
            anyhow::anyhow!(
                "cannot publish on {service}: {e:?}; another focusd is probably running with \
                 publish.prefix = {prefix:?} (stop it, or give this one another prefix)"
            )
        })
}

/// A notifier on the event service `service`.
fn open_notifier(node: &Node<Ipc>, service: &str) -> Result<Notifier<Ipc>> {
    node.service_builder(&service_name(service)?)
        .event()
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("cannot create event service {service}: {e:?}"))?
        .notifier_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("cannot notify on {service}: {e:?}"))
}

/// Publisher of each slice as it is captured (`{prefix}/slice`, sweep mode).
#[derive(Debug)]
struct SlicePublisher {
    publisher: Publisher<Ipc, [u8], StackHeader>,
    /// The stack template's camera facts in a one-slice layout.
    template: StackHeader,
    payload_len: usize,
    sequence: u64,
}

impl StackPublisher {
    /// Creates the services for stacks of `layout` whose headers start from `template`, and
    /// the slice service when `slices` ([`publishes_slices`]).
    ///
    /// # Errors
    /// When /dev/shm is too small, another daemon publishes on the prefix, or iceoryx2 fails.
    pub fn new(
        node: &Node<Ipc>,
        names: &ServiceNames,
        layout: &StackLayout,
        template: &StackHeader,
        p: &PublishConfig,
        slices: bool,
    ) -> Result<Self> {
        let payload_len = layout.payload_len().context("stack geometry")?;
        let payload_len = usize::try_from(payload_len).context("stack larger than memory")?;
        let publisher = open_publisher(node, &names.stack(), payload_len, p, names.prefix())?;
        let notifier = open_notifier(node, &names.stack_ready())?;
        let any_notifier = open_notifier(node, &names.slice_ready())?;
        let slices = if slices {
            let one = slice_layout(layout);
            let len = usize::try_from(one.payload_len().context("slice geometry")?)
                .context("slice larger than memory")?;
            let mut h = StackHeader::default();
            one.write_into(&mut h).context("slice layout")?;
            h.flags = template.flags & (FLAG_INTRINSICS | FLAG_LENS);
            h.intrinsics = template.intrinsics;
            h.lens = template.lens;
            Some(SlicePublisher {
                publisher: open_publisher(node, &names.slice(), len, p, names.prefix())?,
                template: h,
                payload_len: len,
                sequence: 0,
            })
        } else {
            None
        };
        Ok(Self {
            publisher,
            notifier,
            any_notifier,
            slices,
            payload_len,
            zeros: vec![0; payload_len],
        })
    }

    /// Sends `pixels` (one slice, `meta` its frame) of the sweep that started at
    /// `sweep_start_nanos` on the slice service and wakes its listeners. `Ok(false)` when the
    /// daemon publishes no slices.
    ///
    /// # Errors
    /// When no chunk is free (every chunk is held by slow subscribers) or iceoryx2 fails.
    pub fn send_slice(
        &mut self,
        pixels: &[u8],
        meta: SliceMeta,
        sweep_start_nanos: u64,
    ) -> Result<bool> {
        let Some(sp) = self.slices.as_mut() else {
            return Ok(false);
        };
        // A one-slice payload is that slice and nothing else (`slice_layout`): loaned straight
        // from the pixels, one copy.
        if pixels.len() != sp.payload_len {
            bail!(
                "internal: a slice of {} bytes for a message of {}",
                pixels.len(),
                sp.payload_len
            );
        }
        // The sequence counts slices offered: one that cannot be loaned or sent leaves a gap
        // its subscribers see.
        let sequence = sp.sequence;
        sp.sequence += 1;
        let mut sample = sp
            .publisher
            .loan_slice_uninit(sp.payload_len)
            .map_err(|e| anyhow::anyhow!("cannot loan a slice sample: {e:?}"))?
            .write_from_slice(pixels);
        let mut header = sp.template;
        header.sequence = sequence;
        header.sweep_start_nanos = sweep_start_nanos;
        header.sweep_end_nanos = meta.timestamp_nanos;
        header.slice_meta[0] = meta;
        header.publish_nanos = focusd_core::clock::monotonic_nanos();
        *sample.user_header_mut() = header;
        sample
            .send()
            .map_err(|e| anyhow::anyhow!("cannot send a slice: {e:?}"))?;
        let _ = self.any_notifier.notify();
        Ok(true)
    }

    /// Payload bytes of one stack.
    #[must_use]
    pub fn payload_len(&self) -> usize {
        self.payload_len
    }

    /// Loans a zeroed stack sample to be filled in place.
    ///
    /// # Errors
    /// When no chunk is free (every chunk is held by slow subscribers).
    pub fn loan_zeroed(&self) -> Result<SampleMut<Ipc, [u8], StackHeader>> {
        let s = self
            .publisher
            .loan_slice_uninit(self.payload_len)
            .map_err(|e| anyhow::anyhow!("cannot loan a stack sample: {e:?}"))?;
        let s = s.write_from_slice(&self.zeros);
        if s.payload().as_ptr().align_offset(8) != 0 {
            bail!("internal: iceoryx2 placed the stack payload at a misaligned address");
        }
        Ok(s)
    }

    /// Loans a sample initialised from `bytes` (rolling mode).
    ///
    /// # Errors
    /// When no chunk is free or `bytes` has the wrong length.
    pub fn loan_from(&self, bytes: &[u8]) -> Result<SampleMut<Ipc, [u8], StackHeader>> {
        if bytes.len() != self.payload_len {
            bail!(
                "internal: rolling buffer is {} bytes, payload is {}",
                bytes.len(),
                self.payload_len
            );
        }
        let s = self
            .publisher
            .loan_slice_uninit(self.payload_len)
            .map_err(|e| anyhow::anyhow!("cannot loan a stack sample: {e:?}"))?;
        Ok(s.write_from_slice(bytes))
    }

    /// Sends the sample and wakes every listener. Returns how many subscribers got it.
    ///
    /// # Errors
    /// When iceoryx2 fails to deliver.
    pub fn send(&self, sample: SampleMut<Ipc, [u8], StackHeader>) -> Result<usize> {
        let n = sample
            .send()
            .map_err(|e| anyhow::anyhow!("cannot send a stack: {e:?}"))?;
        // A failed wake-up only delays consumers until their timeout; the stack is delivered.
        let _ = self.notifier.notify();
        let _ = self.any_notifier.notify();
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shm_need_scales_with_the_chunk_count() {
        let p = PublishConfig::default();
        assert_eq!(chunk_count(&p), 8 * (2 + 2) + 1);
        let need = shm_bytes_needed(&p, 48_000_000);
        assert!(need > 33 * 48_000_000 && need < 34 * 48_000_000, "{need}");
    }

    #[test]
    fn a_slice_message_holds_one_slice_and_only_sweeps_send_them() {
        let stack = StackLayout {
            slice_count: 16,
            width: 640,
            height: 480,
            row_stride_bytes: 640 * 3,
            pixel_format: focusd_shm_schema::FOURCC_RGB24,
            depth_size: Some((512, 424)),
            ground_truth: true,
        };
        let one = slice_layout(&stack);
        assert_eq!(one.payload_len().unwrap(), 640 * 480 * 3);
        assert_eq!((one.width, one.height, one.slice_count), (640, 480, 1));
        let mut cfg = Config::default();
        assert!(publishes_slices(&cfg), "on by default in sweep mode");
        cfg.sweep.mode = SweepMode::Rolling;
        assert!(
            !publishes_slices(&cfg),
            "rolling stacks come a slice at a time"
        );
        cfg.sweep.mode = SweepMode::Sweep;
        cfg.publish.slices = false;
        assert!(!publishes_slices(&cfg));
    }

    #[test]
    fn too_little_space_is_refused_with_the_amount_and_the_keys() {
        let mut cfg = Config::default();
        cfg.camera.width = 8192;
        cfg.camera.height = 8192;
        let layout = StackLayout {
            slice_count: 64,
            width: 8192,
            height: 8192,
            row_stride_bytes: 8192 * 3,
            pixel_format: focusd_shm_schema::FOURCC_RGB24,
            depth_size: None,
            ground_truth: false,
        };
        // 33 chunks of 12 GiB: no /dev/shm has that.
        let msg = format!("{:#}", check_room(&cfg, &layout).unwrap_err());
        assert!(
            msg.contains("MiB free") && msg.contains("publish.max-subscribers=8"),
            "{msg}"
        );
    }
}
