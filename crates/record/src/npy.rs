//! 2-D `float32` arrays as `.npy` (through `ndarray-npy`): what numpy's `np.load` reads.

use std::path::Path;

use ndarray::Array2;

/// Why an array could not be read.
#[derive(Debug, thiserror::Error)]
pub enum NpyError {
    /// The file could not be opened.
    #[error("cannot open {path}: {source}")]
    Open {
        /// The file.
        path: std::path::PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file is not a 2-D float32/float64 `.npy` array.
    #[error("{path} is not a 2-D float32 or float64 .npy array in C order: {message}")]
    Format {
        /// The file.
        path: std::path::PathBuf,
        /// What the reader said.
        message: String,
    },
}

/// The `.npy` bytes of a row-major `height × width` float32 array (shape `(height, width)`).
///
/// # Panics
/// When `data.len() != width * height`.
#[must_use]
pub fn to_bytes(width: usize, height: usize, data: &[f32]) -> Vec<u8> {
    assert_eq!(
        data.len(),
        width * height,
        "npy data must be width × height values"
    );
    let a = ndarray::ArrayView2::from_shape((height, width), data)
        .unwrap_or_else(|_| unreachable!("the length was checked"));
    let mut out = Vec::new();
    ndarray_npy::WriteNpyExt::write_npy(&a, &mut out)
        .unwrap_or_else(|e| unreachable!("writing to memory cannot fail: {e}"));
    out
}

/// Reads a 2-D float32 (or float64) array; returns `(width, height, row-major values)`.
///
/// # Errors
/// [`NpyError`] naming the file.
pub fn read_f32(path: &Path) -> Result<(usize, usize, Vec<f32>), NpyError> {
    let open = || {
        std::fs::File::open(path).map_err(|source| NpyError::Open {
            path: path.to_owned(),
            source,
        })
    };
    let format = |message: String| NpyError::Format {
        path: path.to_owned(),
        message,
    };
    let a: Array2<f32> = match ndarray_npy::ReadNpyExt::read_npy(open()?) {
        Ok(a) => a,
        Err(first) => {
            let d: Array2<f64> = ndarray_npy::ReadNpyExt::read_npy(open()?)
                .map_err(|_| format(first.to_string()))?;
            #[expect(clippy::cast_possible_truncation, reason = "depths in metres")]
            d.mapv(|v| v as f32)
        }
    };
    let (h, w) = a.dim();
    let data = if a.is_standard_layout() {
        a.into_raw_vec_and_offset().0
    } else {
        a.iter().copied().collect()
    };
    Ok((w, h, data))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrays_round_trip_and_keep_their_shape() {
        let dir = std::env::temp_dir().join(format!("focusd-npy-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.npy");
        let data: Vec<f32> = (0..12u8).map(|i| f32::from(i) * 0.5).collect();
        std::fs::write(&p, to_bytes(4, 3, &data)).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert!(bytes.starts_with(b"\x93NUMPY"));
        let (w, h, back) = read_f32(&p).unwrap();
        assert_eq!((w, h), (4, 3));
        assert_eq!(back, data);
        std::fs::write(&p, b"not an array").unwrap();
        assert!(read_f32(&p).unwrap_err().to_string().contains("a.npy"));
        std::fs::remove_dir_all(dir).unwrap();
    }
}
