//! Writing files that hold camera data: owner-only (directories 0700, files 0600), whole or
//! not at all.

use std::path::{Path, PathBuf};

use image::RgbImage;

/// Creates `dir` (and parents) readable by its owner only: camera frames are private data.
///
/// # Errors
/// When the directory cannot be created.
pub fn create_private_dir(dir: &Path) -> std::io::Result<()> {
    use std::os::unix::fs::DirBuilderExt;
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(dir)
}

/// Writes `bytes` to a new file `path` with mode 0600; refuses to follow or overwrite anything
/// already there.
///
/// # Errors
/// When the file exists or cannot be written.
pub fn write_new_private(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .custom_flags(rustix::fs::OFlags::NOFOLLOW.bits().cast_signed())
        .open(path)?;
    f.write_all(bytes)?;
    f.sync_all()
}

/// Writes `bytes` to `path` with mode 0600, replacing it atomically: the bytes go to a new
/// private file beside it that is renamed over it.
///
/// # Errors
/// When the file cannot be written.
pub fn write_private(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = sibling(path, &format!("part-{}", std::process::id()));
    let _ = std::fs::remove_file(&tmp);
    if let Err(e) = write_new_private(&tmp, bytes).and_then(|()| std::fs::rename(&tmp, path)) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    Ok(())
}

/// `path` with `.{tag}` appended to its file name.
#[must_use]
pub fn sibling(path: &Path, tag: &str) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_owned();
    name.push(format!(".{tag}"));
    path.with_file_name(name)
}

/// The PNG encoding of an RGB image.
///
/// # Errors
/// When encoding fails.
pub fn png_bytes(img: &RgbImage) -> Result<Vec<u8>, image::ImageError> {
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    Ok(png)
}

/// Encodes an RGB image as PNG and writes it with mode 0600 (replacing it atomically).
///
/// # Errors
/// When encoding or writing fails.
pub fn save_png_private(img: &RgbImage, path: &Path) -> Result<(), image::ImageError> {
    write_private(path, &png_bytes(img)?).map_err(image::ImageError::IoError)
}
