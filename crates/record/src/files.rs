//! Writing files that hold camera data: owner-only (directories 0700, files 0600), whole or
//! not at all.

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};

use image::RgbImage;

/// Why an output directory is refused: a sentence fragment after its path.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct UnsafeTarget(pub String);

/// Refuses an output directory that someone else could have planted or could change under
/// us: an existing path that is a symbolic link, not a directory, not owned by this user, or
/// writable by its group or others; or a parent directory that others can write without the
/// sticky bit (so they could swap the path). A missing directory is fine (it will be made
/// privately).
///
/// # Errors
/// [`UnsafeTarget`] saying what is wrong and what to do.
pub fn check_output_dir(dir: &Path) -> Result<(), UnsafeTarget> {
    let euid = rustix::process::geteuid().as_raw();
    if let Ok(meta) = std::fs::symlink_metadata(dir) {
        if meta.file_type().is_symlink() {
            return Err(UnsafeTarget(
                "is a symbolic link; give the directory itself".into(),
            ));
        }
        if !meta.is_dir() {
            return Err(UnsafeTarget(
                "exists and is not a directory; give a new or an own directory".into(),
            ));
        }
        if meta.uid() != euid {
            return Err(UnsafeTarget(format!(
                "belongs to uid {} (you are uid {euid}): camera frames are private, so \
                 focusd writes only into its own directories; give a new path",
                meta.uid()
            )));
        }
        let mode = meta.permissions().mode();
        if mode & 0o022 != 0 {
            return Err(UnsafeTarget(format!(
                "is writable by others (mode {:o}); chmod go-w it or give a new path",
                mode & 0o7777
            )));
        }
    }
    let parent = dir
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    if let Ok(meta) = std::fs::metadata(parent) {
        let mode = meta.permissions().mode();
        if mode & 0o002 != 0 && mode & 0o1000 == 0 {
            return Err(UnsafeTarget(format!(
                "lies in {}, which every user can write and which has no sticky bit (anyone \
                 could replace it); write elsewhere",
                parent.display()
            )));
        }
    }
    Ok(())
}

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

/// Writes `value` as pretty JSON with mode 0600 (replacing the file atomically).
///
/// # Errors
/// When it cannot be encoded or written.
pub fn write_json_private(path: &Path, value: &impl serde::Serialize) -> std::io::Result<()> {
    let json = serde_json::to_vec_pretty(value).map_err(std::io::Error::other)?;
    write_private(path, &json)
}
