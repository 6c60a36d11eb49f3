//! Minimal `.npy` reading and writing (format version 1.0, C order, little endian).

use std::io::Write;
use std::path::Path;

use crate::SimError;

/// Writes a row-major `height × width` float32 array as `.npy` (shape `(height, width)`).
///
/// # Errors
/// The I/O error of creating or writing the file.
///
/// # Panics
/// When `data.len() != width * height`.
pub fn write_npy_f32(
    path: &Path,
    width: usize,
    height: usize,
    data: &[f32],
) -> std::io::Result<()> {
    assert_eq!(
        data.len(),
        width * height,
        "npy data must be width * height values"
    );
    let mut header =
        format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({height}, {width}), }}");
    // Magic (6) + version (2) + header length (2) + header + '\n', padded to 64 bytes.
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut bytes = Vec::with_capacity(10 + header.len() + data.len() * 4);
    bytes.extend_from_slice(b"\x93NUMPY\x01\x00");
    let len = u16::try_from(header.len()).map_err(std::io::Error::other)?;
    bytes.extend_from_slice(&len.to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for v in data {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    let mut f = std::fs::File::create(path)?;
    f.write_all(&bytes)?;
    f.flush()
}

/// Reads a 2-D `.npy` array of `<f4` or `<f8` in C order; returns `(width, height, data)`.
///
/// # Errors
/// [`SimError::ReadNpy`] naming the file and the layout it expects.
pub fn read_npy_f32(path: &Path) -> Result<(usize, usize, Vec<f32>), SimError> {
    let fail = |reason: String| SimError::ReadNpy {
        path: path.to_path_buf(),
        reason,
    };
    let bytes = std::fs::read(path).map_err(|e| fail(e.to_string()))?;
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(fail("not a .npy file (bad magic)".into()));
    }
    let (header_len, header_start) = match bytes[6] {
        1 => (usize::from(u16::from_le_bytes([bytes[8], bytes[9]])), 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => return Err(fail(format!("unsupported .npy version {v}"))),
    };
    let data_start = header_start + header_len;
    let header = bytes
        .get(header_start..data_start)
        .and_then(|h| std::str::from_utf8(h).ok())
        .ok_or_else(|| fail("truncated or non-UTF-8 header".into()))?;
    let wide = if header.contains("'<f4'") {
        false
    } else if header.contains("'<f8'") {
        true
    } else {
        return Err(fail(format!(
            "dtype in header {header:?} is not little-endian float32/float64; save the depth \
             with np.save(path, depth.astype(np.float32))"
        )));
    };
    if header.contains("'fortran_order': True") {
        return Err(fail(
            "Fortran order is not supported; save a C-contiguous array".into(),
        ));
    }
    let shape: Vec<usize> = header
        .split("'shape':")
        .nth(1)
        .and_then(|s| s.split(')').next())
        .map(|s| {
            s.trim_start_matches([' ', '('])
                .split(',')
                .filter_map(|t| t.trim().parse().ok())
                .collect()
        })
        .unwrap_or_default();
    let [height, width] = shape[..] else {
        return Err(fail(format!(
            "shape {shape:?} is not 2-D (height, width); squeeze the array first"
        )));
    };
    let n = width * height;
    let elem = if wide { 8 } else { 4 };
    let raw = bytes
        .get(data_start..data_start + n * elem)
        .ok_or_else(|| fail(format!("file ends before {n} values")))?;
    let data = if wide {
        raw.chunks_exact(8)
            .map(|c| {
                let mut b = [0u8; 8];
                b.copy_from_slice(c);
                f64::from_le_bytes(b) as f32
            })
            .collect()
    } else {
        raw.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    };
    Ok((width, height, data))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_round_trips_and_header_is_aligned() {
        let dir = std::env::temp_dir().join(format!("focusd-sim-npy-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.npy");
        let data: Vec<f32> = (0..12).map(|i| i as f32 * 0.5).collect();
        write_npy_f32(&p, 4, 3, &data).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let header_len = usize::from(u16::from_le_bytes([bytes[8], bytes[9]]));
        assert_eq!((10 + header_len) % 64, 0);
        assert_eq!(bytes.len(), 10 + header_len + 48);
        let (w, h, back) = read_npy_f32(&p).unwrap();
        assert_eq!((w, h), (4, 3));
        assert_eq!(back, data);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
