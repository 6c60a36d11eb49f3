//! Feeds arbitrary statistics messages (what any process on the prefix may publish) to the
//! accessors `focusctl status` uses: they must never panic, never yield more than
//! `MAX_STAT_ENTRIES` entries or a key with a NUL, and what `printable` makes of any name or
//! key must hold no control character. A valid message re-encodes to the same entries.
//! Run: `cargo fuzz run stats_message` in shm-schema/ (see shm-schema/fuzz/README.md).
#![no_main]

use focusd_shm_schema::{printable, StatsMessage, MAX_STAT_ENTRIES};
use libfuzzer_sys::fuzz_target;

fn take<const N: usize>(data: &mut &[u8]) -> [u8; N] {
    let mut out = [0u8; N];
    let n = data.len().min(N);
    out[..n].copy_from_slice(&data[..n]);
    *data = &data[n..];
    out
}

fuzz_target!(|input: &[u8]| {
    let mut data = input;
    let mut m = StatsMessage::default();
    let head: [u8; 4] = take(&mut data);
    if head[0] % 8 == 0 {
        m.magic = u32::from_le_bytes(take(&mut data));
        m.layout_version = u32::from_le_bytes(take(&mut data));
    }
    m.entry_count = u32::from(head[1]) | (u32::from(head[2] % 4) << 30);
    m.uptime_s = f64::from_le_bytes(take(&mut data));
    m.name = take(&mut data);
    for e in &mut m.entries {
        e.key = take(&mut data);
        e.value = f64::from_le_bytes(take(&mut data));
    }
    let valid = m.is_valid();
    let name = m.name();
    assert!(!name.contains('\0'));
    assert!(!printable(&name).chars().any(char::is_control));
    let entries: Vec<(String, f64)> = m.entries().collect();
    assert!(entries.len() <= MAX_STAT_ENTRIES);
    for (k, _) in &entries {
        assert!(!k.contains('\0'));
        assert!(!printable(k).chars().any(char::is_control));
        std::hint::black_box(m.get(k));
    }
    if valid {
        let refs: Vec<(&str, f64)> = entries.iter().map(|(k, v)| (k.as_str(), *v)).collect();
        let again = StatsMessage::new(&name, &refs);
        assert!(again.is_valid());
        let back: Vec<(String, f64)> = again.entries().collect();
        // Keys that were not valid UTF-8 were replaced (and may have grown past 24 bytes, to
        // be cut again): only compare the ones that survive unchanged.
        for ((k0, v0), (k1, v1)) in entries.iter().zip(&back) {
            if k0.len() <= 24 && !k0.contains('\u{fffd}') {
                assert_eq!(k0, k1);
                assert_eq!(v0.to_bits(), v1.to_bits());
            }
        }
        assert_eq!(back.len(), entries.len());
    }
});
