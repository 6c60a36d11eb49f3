//! The ioctls the `v4l` crate's safe API does not cover the way the backend needs them:
//! mmap streaming that re-queues a buffer as soon as it has been converted and never panics
//! on teardown after an unplug, control enumeration that tolerates every control type, and
//! `VIDIOC_G_CTRL` / `VIDIOC_S_CTRL`. Every ioctl goes through `v4l::v4l2::ioctl`.

use std::io;
use std::mem;
use std::os::raw::{c_int, c_void};
use std::sync::Arc;

use v4l::device::Handle;
use v4l::v4l2::vidioc;
use v4l::v4l_sys::{v4l2_buffer, v4l2_control, v4l2_query_ext_ctrl, v4l2_requestbuffers};

use crate::controls::{ControlDesc, ControlIo, ControlKind};

const BUF_TYPE_VIDEO_CAPTURE: u32 = 1;
const MEMORY_MMAP: u32 = 1;
const CTRL_FLAG_NEXT_CTRL: u32 = 0x8000_0000;
const CTRL_FLAG_NEXT_COMPOUND: u32 = 0x4000_0000;

/// `V4L2_BUF_FLAG_ERROR`.
pub const BUF_FLAG_ERROR: u32 = 0x0000_0040;
/// `V4L2_BUF_FLAG_TIMESTAMP_MASK`.
pub const BUF_FLAG_TIMESTAMP_MASK: u32 = 0x0000_e000;
/// `V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC`.
pub const BUF_FLAG_TIMESTAMP_MONOTONIC: u32 = 0x0000_2000;

/// Runs one ioctl on `fd` with `arg` as its argument struct.
fn ioctl<T>(fd: c_int, request: vidioc::_IOC_TYPE, arg: &mut T) -> io::Result<()> {
    // SAFETY: `arg` is a live, exclusively borrowed struct of the type `request` encodes
    // (every caller pairs the request with its own argument type); the kernel reads and
    // writes only within it.
    unsafe { v4l::v4l2::ioctl(fd, request, std::ptr::from_mut(arg).cast::<c_void>()) }
}

fn zeroed<T: Copy>() -> T {
    // SAFETY: only instantiated with the plain-old-data bindgen structs of the V4L2 UAPI,
    // for which all-zero bytes is the documented initial state.
    unsafe { mem::zeroed() }
}

/// Every control the driver reports, class markers included, any type.
///
/// # Errors
/// The first ioctl's error (a device without controls yields an empty list).
pub fn query_controls(fd: c_int) -> io::Result<Vec<ControlDesc>> {
    let mut out = Vec::new();
    let mut q: v4l2_query_ext_ctrl = zeroed();
    loop {
        q.id |= CTRL_FLAG_NEXT_CTRL | CTRL_FLAG_NEXT_COMPOUND;
        match ioctl(fd, vidioc::VIDIOC_QUERY_EXT_CTRL, &mut q) {
            Ok(()) => {}
            Err(e) if e.raw_os_error() == Some(libc::EINVAL) => break,
            Err(e) => return Err(e),
        }
        let name_bytes: Vec<u8> = q
            .name
            .iter()
            .take_while(|&&c| c != 0)
            .map(|&c| c.to_ne_bytes()[0])
            .collect();
        out.push(ControlDesc {
            id: q.id,
            name: String::from_utf8_lossy(&name_bytes).into_owned(),
            kind: ControlKind::from_raw(q.type_),
            min: q.minimum,
            max: q.maximum,
            step: q.step,
            default: q.default_value,
            flags: q.flags,
        });
    }
    Ok(out)
}

/// Control access through one open fd.
#[derive(Debug, Clone, Copy)]
pub struct FdControls(pub c_int);

impl ControlIo for FdControls {
    fn get(&mut self, id: u32) -> io::Result<i32> {
        let mut c = v4l2_control { id, value: 0 };
        ioctl(self.0, vidioc::VIDIOC_G_CTRL, &mut c)?;
        Ok(c.value)
    }

    fn set(&mut self, id: u32, value: i32) -> io::Result<()> {
        let mut c = v4l2_control { id, value };
        ioctl(self.0, vidioc::VIDIOC_S_CTRL, &mut c)
    }
}

/// One mapped buffer.
#[derive(Debug)]
struct Mapping {
    ptr: *mut c_void,
    len: usize,
}

/// A dequeued buffer's metadata.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dequeued {
    /// Buffer index (pass back to [`MmapQueue::requeue`]).
    pub index: usize,
    /// Bytes of payload.
    pub bytes_used: usize,
    /// `V4L2_BUF_FLAG_*`.
    pub flags: u32,
    /// Driver sequence counter.
    pub sequence: u32,
    /// Buffer timestamp in nanoseconds (clock per `flags`).
    pub timestamp_nanos: u64,
}

/// mmap streaming I/O on a capture node.
pub struct MmapQueue {
    handle: Arc<Handle>,
    maps: Vec<Mapping>,
    streaming: bool,
}

impl std::fmt::Debug for MmapQueue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MmapQueue")
            .field("fd", &self.handle.fd())
            .field("buffers", &self.maps.len())
            .field("streaming", &self.streaming)
            .finish()
    }
}

// SAFETY: the raw pointers are private mappings of device memory owned by this value alone
// and only dereferenced through `&self`/`&mut self`; moving the owner between threads is fine.
unsafe impl Send for MmapQueue {}

impl MmapQueue {
    /// Requests `count` mmap buffers and maps them.
    ///
    /// # Errors
    /// The ioctl or mmap error.
    pub fn new(handle: Arc<Handle>, count: u32) -> io::Result<Self> {
        let fd = handle.fd();
        let mut req: v4l2_requestbuffers = zeroed();
        req.count = count;
        req.type_ = BUF_TYPE_VIDEO_CAPTURE;
        req.memory = MEMORY_MMAP;
        ioctl(fd, vidioc::VIDIOC_REQBUFS, &mut req)?;
        let mut queue = Self {
            handle,
            maps: Vec::new(),
            streaming: false,
        };
        for index in 0..req.count {
            let mut buf = Self::buffer_desc(index);
            ioctl(fd, vidioc::VIDIOC_QUERYBUF, &mut buf)?;
            let len = buf.length as usize;
            // SAFETY: reading the `offset` member of the union is what QUERYBUF fills for
            // MMAP memory.
            let offset = unsafe { buf.m.offset };
            // SAFETY: maps `len` bytes of the buffer the driver just described at `offset`
            // of this fd; the result is checked and unmapped in Drop.
            let ptr = unsafe {
                v4l::v4l2::mmap(
                    std::ptr::null_mut(),
                    len,
                    libc::PROT_READ | libc::PROT_WRITE,
                    libc::MAP_SHARED,
                    fd,
                    libc::off_t::from(offset),
                )
            }?;
            queue.maps.push(Mapping { ptr, len });
        }
        Ok(queue)
    }

    /// Number of buffers the driver granted.
    #[must_use]
    pub fn len(&self) -> usize {
        self.maps.len()
    }

    /// Whether the driver granted none.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.maps.is_empty()
    }

    fn buffer_desc(index: u32) -> v4l2_buffer {
        let mut buf: v4l2_buffer = zeroed();
        buf.index = index;
        buf.type_ = BUF_TYPE_VIDEO_CAPTURE;
        buf.memory = MEMORY_MMAP;
        buf
    }

    /// Queues every buffer and starts streaming.
    ///
    /// # Errors
    /// The QBUF or STREAMON error.
    pub fn start(&mut self) -> io::Result<()> {
        for index in 0..self.maps.len() {
            self.requeue(index)?;
        }
        let mut typ = c_int::try_from(BUF_TYPE_VIDEO_CAPTURE).unwrap_or(1);
        ioctl(self.handle.fd(), vidioc::VIDIOC_STREAMON, &mut typ)?;
        self.streaming = true;
        Ok(())
    }

    /// Waits up to `timeout_ms` for a buffer (or an error) to be ready.
    ///
    /// A signal interrupting the wait (`EINTR`: poll(2) is never restarted, and the daemon's
    /// SIGTERM handler lands here) returns `true` early, so the caller tries to dequeue and
    /// waits again rather than failing the frame.
    ///
    /// # Errors
    /// The poll error.
    pub fn wait(&self, timeout_ms: i32) -> io::Result<bool> {
        match self.handle.poll(libc::POLLIN, timeout_ms) {
            Ok(ready) => Ok(ready > 0),
            Err(e) if e.kind() == io::ErrorKind::Interrupted => Ok(true),
            Err(e) => Err(e),
        }
    }

    /// Dequeues one filled buffer (the fd is non-blocking: `WouldBlock` when none is ready).
    ///
    /// # Errors
    /// The DQBUF error (ENODEV after an unplug, EIO after a fatal driver error).
    pub fn dequeue(&mut self) -> io::Result<Dequeued> {
        let mut buf = Self::buffer_desc(0);
        ioctl(self.handle.fd(), vidioc::VIDIOC_DQBUF, &mut buf)?;
        let secs = u64::try_from(buf.timestamp.tv_sec).unwrap_or(0);
        let micros = u64::try_from(buf.timestamp.tv_usec).unwrap_or(0);
        Ok(Dequeued {
            index: buf.index as usize,
            bytes_used: buf.bytesused as usize,
            flags: buf.flags,
            sequence: buf.sequence,
            timestamp_nanos: secs * 1_000_000_000 + micros * 1000,
        })
    }

    /// The payload of a dequeued buffer.
    #[must_use]
    pub fn data(&self, d: &Dequeued) -> &[u8] {
        let Some(map) = self.maps.get(d.index) else {
            return &[];
        };
        // SAFETY: `map` is a live mapping of `map.len` bytes; the buffer is dequeued (the
        // driver does not write it until it is re-queued, which needs `&mut self`).
        let all = unsafe { std::slice::from_raw_parts(map.ptr.cast::<u8>(), map.len) };
        &all[..d.bytes_used.min(map.len)]
    }

    /// Gives a buffer back to the driver.
    ///
    /// # Errors
    /// The QBUF error.
    pub fn requeue(&mut self, index: usize) -> io::Result<()> {
        let mut buf = Self::buffer_desc(u32::try_from(index).unwrap_or(u32::MAX));
        ioctl(self.handle.fd(), vidioc::VIDIOC_QBUF, &mut buf)
    }
}

impl Drop for MmapQueue {
    fn drop(&mut self) {
        // Errors are expected after an unplug (ENODEV) and cannot be acted upon here.
        if self.streaming {
            let mut typ = c_int::try_from(BUF_TYPE_VIDEO_CAPTURE).unwrap_or(1);
            let _ = ioctl(self.handle.fd(), vidioc::VIDIOC_STREAMOFF, &mut typ);
        }
        for map in self.maps.drain(..) {
            // SAFETY: unmaps exactly the region mmap returned; no slice into it outlives
            // `&self`, and this is the last use.
            let _ = unsafe { v4l::v4l2::munmap(map.ptr, map.len) };
        }
        let mut req: v4l2_requestbuffers = zeroed();
        req.type_ = BUF_TYPE_VIDEO_CAPTURE;
        req.memory = MEMORY_MMAP;
        let _ = ioctl(self.handle.fd(), vidioc::VIDIOC_REQBUFS, &mut req);
    }
}
