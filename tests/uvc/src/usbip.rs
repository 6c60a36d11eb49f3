//! The USB/IP wire format between the kernel's `vhci-hcd` (the host side) and a device
//! (this emulated camera): `CMD_SUBMIT` / `CMD_UNLINK` in, `RET_SUBMIT` / `RET_UNLINK` out.
//! Every field is big-endian; every header is 48 bytes. Free of sockets: [`read_command`]
//! reads from any [`Read`], the encoders return bytes.
//!
//! A submit carries its OUT data after the header, then, for an isochronous URB, one
//! 16-byte descriptor per packet. A reply carries its IN data packed (the packets' actual
//! lengths back to back), then the descriptors again with their actual lengths; the host
//! moves each packet to its offset.

use std::io::{self, Read};

/// `USBIP_CMD_SUBMIT`.
pub const CMD_SUBMIT: u32 = 1;
/// `USBIP_CMD_UNLINK`.
pub const CMD_UNLINK: u32 = 2;
/// `USBIP_RET_SUBMIT`.
pub const RET_SUBMIT: u32 = 3;
/// `USBIP_RET_UNLINK`.
pub const RET_UNLINK: u32 = 4;
/// Every header's size.
pub const HEADER_BYTES: usize = 48;
/// One isochronous packet descriptor's size.
pub const ISO_DESCRIPTOR_BYTES: usize = 16;
/// `-EPIPE`: the endpoint stalled (a refused control request).
pub const STATUS_STALL: i32 = -32;
/// `-ECONNRESET`: the URB was unlinked before it completed.
pub const STATUS_UNLINKED: i32 = -104;
/// The largest transfer this device accepts (a 640×480 YUYV frame is 600 KiB; the host
/// never asks for more than 32 packets of 3 KiB per URB).
pub const MAX_TRANSFER_BYTES: u32 = 1 << 20;
/// The most isochronous packets per URB this device accepts.
pub const MAX_ISO_PACKETS: u32 = 1024;

/// One isochronous packet of a URB.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct IsoPacket {
    /// Where the packet starts in the URB's buffer.
    pub offset: u32,
    /// Room for the packet.
    pub length: u32,
    /// Bytes the device put in it.
    pub actual_length: u32,
    /// 0, or a negative errno.
    pub status: i32,
}

/// A `CMD_SUBMIT`: one URB to complete.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Submit {
    /// The host's number for this URB; the reply carries it back.
    pub seqnum: u32,
    /// Bus and device number as the host knows them.
    pub devid: u32,
    /// Device to host.
    pub direction_in: bool,
    /// Endpoint number (0 = control).
    pub endpoint: u32,
    /// The URB's transfer flags.
    pub transfer_flags: u32,
    /// Room (IN) or data (OUT) in bytes.
    pub transfer_length: u32,
    /// Isochronous start frame.
    pub start_frame: i32,
    /// Polling interval.
    pub interval: i32,
    /// The control request (endpoint 0 only).
    pub setup: [u8; 8],
    /// The OUT data.
    pub out_data: Vec<u8>,
    /// The isochronous packets (none for other URBs).
    pub iso: Vec<IsoPacket>,
}

/// One command from the host.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Command {
    /// Complete this URB.
    Submit(Submit),
    /// Cancel the URB numbered `victim`.
    Unlink {
        /// This command's own number (the reply carries it).
        seqnum: u32,
        /// Bus and device number.
        devid: u32,
        /// The URB to cancel.
        victim: u32,
    },
}

/// Why no command could be read.
#[derive(Debug, thiserror::Error)]
pub enum WireError {
    /// The host closed the connection (detached) at a command boundary.
    #[error("the host closed the USB/IP connection")]
    Closed,
    /// Reading failed.
    #[error("reading from the USB/IP connection failed: {0}")]
    Io(#[from] io::Error),
    /// The bytes are not a command this device understands.
    #[error("malformed USB/IP command: {0}")]
    Malformed(String),
}

fn be32(b: &[u8], at: usize) -> u32 {
    u32::from_be_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

fn be_i32(b: &[u8], at: usize) -> i32 {
    i32::from_be_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

/// Reads one command.
///
/// # Errors
/// [`WireError::Closed`] when the connection ends before a header, [`WireError::Malformed`]
/// for an unknown command or sizes beyond [`MAX_TRANSFER_BYTES`] / [`MAX_ISO_PACKETS`].
pub fn read_command(r: &mut impl Read) -> Result<Command, WireError> {
    let mut h = [0u8; HEADER_BYTES];
    let mut got = 0;
    while got < HEADER_BYTES {
        match r.read(&mut h[got..]) {
            Ok(0) if got == 0 => return Err(WireError::Closed),
            Ok(0) => return Err(WireError::Io(io::ErrorKind::UnexpectedEof.into())),
            Ok(n) => got += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(WireError::Io(e)),
        }
    }
    let (command, seqnum, devid) = (be32(&h, 0), be32(&h, 4), be32(&h, 8));
    let direction_in = be32(&h, 12) == 1;
    let endpoint = be32(&h, 16);
    match command {
        CMD_SUBMIT => {
            let transfer_length = be32(&h, 24);
            let packets = be_i32(&h, 32);
            if transfer_length > MAX_TRANSFER_BYTES {
                return Err(WireError::Malformed(format!(
                    "URB {seqnum} asks for {transfer_length} bytes, more than the {MAX_TRANSFER_BYTES} this device handles"
                )));
            }
            // Not an isochronous URB: the host sends 0 (or -1) packets.
            let packets = u32::try_from(packets).unwrap_or(0);
            if packets > MAX_ISO_PACKETS {
                return Err(WireError::Malformed(format!(
                    "URB {seqnum} has {packets} isochronous packets, more than {MAX_ISO_PACKETS}"
                )));
            }
            let mut setup = [0u8; 8];
            setup.copy_from_slice(&h[40..48]);
            let mut out_data = Vec::new();
            if !direction_in && transfer_length > 0 {
                out_data = vec![0u8; transfer_length as usize];
                r.read_exact(&mut out_data)?;
            }
            let mut iso = Vec::with_capacity(packets as usize);
            let mut d = [0u8; ISO_DESCRIPTOR_BYTES];
            for _ in 0..packets {
                r.read_exact(&mut d)?;
                iso.push(IsoPacket {
                    offset: be32(&d, 0),
                    length: be32(&d, 4),
                    actual_length: be32(&d, 8),
                    status: be_i32(&d, 12),
                });
            }
            Ok(Command::Submit(Submit {
                seqnum,
                devid,
                direction_in,
                endpoint,
                transfer_flags: be32(&h, 20),
                transfer_length,
                start_frame: be_i32(&h, 28),
                interval: be_i32(&h, 36),
                setup,
                out_data,
                iso,
            }))
        }
        CMD_UNLINK => Ok(Command::Unlink {
            seqnum,
            devid,
            victim: be32(&h, 20),
        }),
        other => Err(WireError::Malformed(format!(
            "command {other:#x} (seqnum {seqnum}) is neither CMD_SUBMIT nor CMD_UNLINK"
        ))),
    }
}

fn basic(out: &mut Vec<u8>, command: u32, seqnum: u32, devid: u32) {
    for v in [command, seqnum, devid, 0, 0] {
        out.extend_from_slice(&v.to_be_bytes());
    }
}

/// The `RET_SUBMIT` of a non-isochronous URB: `status` and, for IN, `data` (at most the
/// URB's room: the caller truncates).
#[must_use]
pub fn ret_submit(urb: &Submit, status: i32, data: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER_BYTES + data.len());
    basic(&mut out, RET_SUBMIT, urb.seqnum, urb.devid);
    let actual = if urb.direction_in {
        u32::try_from(data.len()).unwrap_or(u32::MAX)
    } else {
        urb.transfer_length
    };
    let actual = if status == 0 { actual } else { 0 };
    for v in [
        status.to_be_bytes(),
        actual.to_be_bytes(),
        0i32.to_be_bytes(),
        0i32.to_be_bytes(),
        0i32.to_be_bytes(),
    ] {
        out.extend_from_slice(&v);
    }
    out.extend_from_slice(&[0u8; 8]);
    if urb.direction_in && status == 0 {
        out.extend_from_slice(data);
    }
    out
}

/// The `RET_SUBMIT` of an isochronous IN URB: `packets[i]` goes into the URB's packet `i`
/// (packets beyond `packets.len()` come back empty). Each packet is cut to its room.
#[must_use]
pub fn ret_submit_iso(urb: &Submit, packets: &[Vec<u8>]) -> Vec<u8> {
    let mut data = Vec::new();
    let mut descriptors = Vec::with_capacity(urb.iso.len() * ISO_DESCRIPTOR_BYTES);
    for (i, slot) in urb.iso.iter().enumerate() {
        let payload = packets.get(i).map_or(&[][..], Vec::as_slice);
        let n = payload.len().min(slot.length as usize);
        data.extend_from_slice(&payload[..n]);
        let n = u32::try_from(n).unwrap_or(0);
        for v in [slot.offset, slot.length, n, 0] {
            descriptors.extend_from_slice(&v.to_be_bytes());
        }
    }
    let mut out = Vec::with_capacity(HEADER_BYTES + data.len() + descriptors.len());
    basic(&mut out, RET_SUBMIT, urb.seqnum, urb.devid);
    let actual = i32::try_from(data.len()).unwrap_or(i32::MAX);
    let count = i32::try_from(urb.iso.len()).unwrap_or(i32::MAX);
    // status, actual length, start frame, packets, error count.
    for v in [0, actual, urb.start_frame, count, 0] {
        out.extend_from_slice(&v.to_be_bytes());
    }
    out.extend_from_slice(&[0u8; 8]);
    out.extend_from_slice(&data);
    out.extend_from_slice(&descriptors);
    out
}

/// The `RET_UNLINK` answering unlink command `seqnum`: `status` is [`STATUS_UNLINKED`] when
/// the URB was cancelled here, 0 when it had already completed.
#[must_use]
pub fn ret_unlink(seqnum: u32, devid: u32, status: i32) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER_BYTES);
    basic(&mut out, RET_UNLINK, seqnum, devid);
    out.extend_from_slice(&status.to_be_bytes());
    out.extend_from_slice(&[0u8; 24]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(
        command: u32,
        seqnum: u32,
        dir_in: bool,
        ep: u32,
        rest: [u32; 5],
        setup: [u8; 8],
    ) -> Vec<u8> {
        let mut h = Vec::new();
        for v in [command, seqnum, 7, u32::from(dir_in), ep] {
            h.extend_from_slice(&v.to_be_bytes());
        }
        for v in rest {
            h.extend_from_slice(&v.to_be_bytes());
        }
        h.extend_from_slice(&setup);
        h
    }

    #[test]
    fn reads_a_control_out_submit_with_its_data() {
        let mut b = header(
            CMD_SUBMIT,
            5,
            false,
            0,
            [0, 3, 0, 0, 0],
            [0x21, 1, 0, 6, 0, 1, 3, 0],
        );
        b.extend_from_slice(&[9, 8, 7]);
        let Command::Submit(s) = read_command(&mut b.as_slice()).expect("reads") else {
            panic!("not a submit")
        };
        assert_eq!(
            (s.seqnum, s.devid, s.direction_in, s.endpoint),
            (5, 7, false, 0)
        );
        assert_eq!(s.out_data, vec![9, 8, 7]);
        assert_eq!(s.setup[1], 1);
        assert!(s.iso.is_empty());
    }

    #[test]
    fn reads_iso_descriptors_and_answers_them_packed() {
        let mut b = header(CMD_SUBMIT, 9, true, 1, [0, 30, 4, 2, 1], [0; 8]);
        for (off, len) in [(0u32, 15u32), (15, 15)] {
            for v in [off, len, 0, 0] {
                b.extend_from_slice(&v.to_be_bytes());
            }
        }
        let Command::Submit(s) = read_command(&mut b.as_slice()).expect("reads") else {
            panic!("not a submit")
        };
        assert_eq!(s.iso.len(), 2);
        let reply = ret_submit_iso(&s, &[vec![1; 20], vec![2; 3]]);
        // 15 (cut to the room) + 3 bytes of data, two descriptors.
        assert_eq!(reply.len(), HEADER_BYTES + 18 + 2 * ISO_DESCRIPTOR_BYTES);
        assert_eq!(be32(&reply, 0), RET_SUBMIT);
        assert_eq!(be32(&reply, 4), 9);
        assert_eq!(
            be32(&reply, 24),
            18,
            "actual length is the sum of the packets"
        );
        assert_eq!(be_i32(&reply, 32), 2, "number of packets echoed");
        let d1 = HEADER_BYTES + 18 + ISO_DESCRIPTOR_BYTES;
        assert_eq!((be32(&reply, d1), be32(&reply, d1 + 8)), (15, 3));
    }

    #[test]
    fn a_stalled_in_request_carries_no_data() {
        let s = Submit {
            seqnum: 1,
            devid: 0,
            direction_in: true,
            endpoint: 0,
            transfer_flags: 0,
            transfer_length: 64,
            start_frame: 0,
            interval: 0,
            setup: [0; 8],
            out_data: Vec::new(),
            iso: Vec::new(),
        };
        let r = ret_submit(&s, STATUS_STALL, &[1, 2, 3]);
        assert_eq!(r.len(), HEADER_BYTES);
        assert_eq!(be_i32(&r, 20), STATUS_STALL);
        assert_eq!(ret_submit(&s, 0, &[1, 2, 3]).len(), HEADER_BYTES + 3);
    }

    #[test]
    fn refuses_what_it_cannot_be() {
        let b = header(9, 1, true, 0, [0; 5], [0; 8]);
        assert!(
            matches!(read_command(&mut b.as_slice()), Err(WireError::Malformed(m)) if m.contains("0x9"))
        );
        let b = header(
            CMD_SUBMIT,
            1,
            true,
            1,
            [0, MAX_TRANSFER_BYTES + 1, 0, 0, 0],
            [0; 8],
        );
        assert!(matches!(
            read_command(&mut b.as_slice()),
            Err(WireError::Malformed(_))
        ));
        assert!(matches!(
            read_command(&mut [].as_slice()),
            Err(WireError::Closed)
        ));
        let b = header(CMD_UNLINK, 4, false, 0, [3, 0, 0, 0, 0], [0; 8]);
        assert_eq!(
            read_command(&mut b.as_slice()).expect("reads"),
            Command::Unlink {
                seqnum: 4,
                devid: 7,
                victim: 3
            }
        );
        assert_eq!(ret_unlink(4, 7, STATUS_UNLINKED).len(), HEADER_BYTES);
    }
}
