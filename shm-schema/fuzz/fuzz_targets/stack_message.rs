//! Feeds arbitrary headers and payloads to `StackView::new` and `DepthView::new`: any input
//! must either be rejected with an error or give views whose every accessor stays in bounds.
//! Run: `cargo fuzz run stack_message` in shm-schema/ (see shm-schema/fuzz/README.md).
#![no_main]

use libfuzzer_sys::fuzz_target;
use focusd_shm_schema::{BlockRef, DepthHeader, DepthView, StackHeader, StackView};

struct Cursor<'a>(&'a [u8]);

impl Cursor<'_> {
    fn u32(&mut self) -> u32 {
        let mut b = [0u8; 4];
        let n = self.0.len().min(4);
        b[..n].copy_from_slice(&self.0[..n]);
        self.0 = &self.0[n..];
        u32::from_le_bytes(b)
    }
    fn u64(&mut self) -> u64 {
        u64::from(self.u32()) | (u64::from(self.u32()) << 32)
    }
    fn small(&mut self, max: u32) -> u32 {
        self.u32() % (max + 1)
    }
    fn block(&mut self) -> BlockRef {
        // Mostly small offsets so that accepted messages happen often enough to matter.
        let wide = self.u32() % 8 == 0;
        let (offset, length) = if wide {
            (self.u64(), self.u64())
        } else {
            (u64::from(self.small(4096)), u64::from(self.small(4096)))
        };
        BlockRef { offset, length }
    }
}

fuzz_target!(|data: &[u8]| {
    let mut c = Cursor(data);
    let mut h = StackHeader::default();
    if c.u32() % 16 == 0 {
        h.magic = c.u32();
        h.layout_version = c.u32();
    }
    h.slice_count = c.small(70);
    h.width = c.small(40);
    h.height = c.small(40);
    h.row_stride_bytes = c.small(200);
    h.pixel_format = match c.small(3) {
        0 => focusd_shm_schema::FOURCC_RGB24,
        1 => focusd_shm_schema::FOURCC_YUYV,
        _ => c.u32(),
    };
    h.flags = c.small(63);
    h.slices = c.block();
    h.depth = c.block();
    h.ground_truth = c.block();
    h.depth_meta.width = c.small(40);
    h.depth_meta.height = c.small(40);
    let mut d = DepthHeader::default();
    focusd_shm_schema::DepthLayout { width: c.small(20).max(1), height: c.small(20).max(1) }
        .write_into(&mut d, "fuzz");
    if c.u32() % 2 == 0 {
        d.depth = c.block();
        d.confidence = c.block();
        d.width = c.small(30);
    }
    // The payload: the rest of the input, copied into 8-byte aligned memory (as iceoryx2 gives),
    // sometimes deliberately misaligned by one byte.
    let rest = c.0;
    let mut words = vec![0u64; rest.len() / 8 + 2];
    let bytes: &mut [u8] = bytemuck::cast_slice_mut(&mut words);
    let shift = usize::from(rest.first().is_some_and(|b| b % 7 == 0));
    bytes[shift..shift + rest.len()].copy_from_slice(rest);
    let payload = &bytes[shift..shift + rest.len()];
    if let Ok(v) = StackView::new(&h, payload) {
        for i in 0..=v.len() {
            if let Some(s) = v.slice(i) {
                std::hint::black_box(s.iter().map(|&b| u64::from(b)).sum::<u64>());
            }
        }
        std::hint::black_box((v.depth_m().map(<[f32]>::len), v.ground_truth_m().map(<[f32]>::len)));
        std::hint::black_box(v.slice_meta().len());
    }
    if let Ok(v) = DepthView::new(&d, payload) {
        assert_eq!(v.depth_m().len(), v.confidence().len());
    }
});
