//! Reading RGB-D depth maps stored as `.npy` (through `ndarray-npy`).

use std::path::Path;

use ndarray::Array2;

use crate::SimError;

/// Reads a 2-D `.npy` array of float32 or float64 in C order; returns `(width, height, data)`.
///
/// # Errors
/// [`SimError::ReadNpy`] naming the file and the layout it expects.
pub fn read_npy_f32(path: &Path) -> Result<(usize, usize, Vec<f32>), SimError> {
    let fail = |reason: String| SimError::ReadNpy {
        path: path.to_path_buf(),
        reason,
    };
    let open = || std::fs::File::open(path).map_err(|e| fail(e.to_string()));
    let a: Array2<f32> = match ndarray_npy::ReadNpyExt::read_npy(open()?) {
        Ok(a) => a,
        Err(first) => {
            let wide: Array2<f64> = ndarray_npy::ReadNpyExt::read_npy(open()?).map_err(|_| {
                fail(format!(
                    "{first}; store the depth as a 2-D (height, width) array: \
                     np.save(path, depth.astype(np.float32))"
                ))
            })?;
            wide.mapv(|v| v as f32)
        }
    };
    let (h, w) = a.dim();
    Ok((w, h, a.iter().copied().collect()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn float32_and_float64_arrays_read_and_others_are_refused_with_the_fix() {
        let dir = std::env::temp_dir().join(format!("focusd-sim-npy-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.npy");
        let data: Vec<f32> = (0..12u8).map(|i| f32::from(i) * 0.5).collect();
        let a = Array2::from_shape_vec((3, 4), data.clone()).unwrap();
        ndarray_npy::write_npy(&p, &a).unwrap();
        assert_eq!(read_npy_f32(&p).unwrap(), (4, 3, data.clone()));
        ndarray_npy::write_npy(&p, &a.mapv(f64::from)).unwrap();
        assert_eq!(read_npy_f32(&p).unwrap(), (4, 3, data));
        ndarray_npy::write_npy(&p, &ndarray::Array1::<f32>::zeros(5)).unwrap();
        let e = read_npy_f32(&p).unwrap_err().to_string();
        assert!(e.contains("a.npy") && e.contains("astype"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
