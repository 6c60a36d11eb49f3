//! Control bookkeeping: names as `v4l2-ctl` spells them, the locks held for a sweep
//! (autofocus off, exposure manual, white balance manual), the swept control, read-back after
//! every set, and restoring every control that was changed.
//!
//! The device side is the small [`ControlIo`] trait so the logic is tested on the host.

use std::io;

use focusd_core::device::ControlRange;

use crate::config::ExposureSetting;

/// Standard V4L2 control IDs the backend locks (from `linux/v4l2-controls.h`).
pub mod ids {
    /// `brightness` (user class).
    pub const BRIGHTNESS: u32 = 0x0098_0900;
    /// `white_balance_automatic` (user class).
    pub const AUTO_WHITE_BALANCE: u32 = 0x0098_090c;
    /// `auto_exposure` menu (camera class).
    pub const EXPOSURE_AUTO: u32 = 0x009a_0901;
    /// `exposure_time_absolute`, 100 µs units (camera class).
    pub const EXPOSURE_ABSOLUTE: u32 = 0x009a_0902;
    /// `focus_absolute` (camera class).
    pub const FOCUS_ABSOLUTE: u32 = 0x009a_090a;
    /// `focus_automatic_continuous`, legacy name `focus_auto` (camera class).
    pub const FOCUS_AUTO: u32 = 0x009a_090c;
    /// `V4L2_EXPOSURE_MANUAL` in the `auto_exposure` menu.
    pub const EXPOSURE_MANUAL: i32 = 1;
}

/// Control flags that matter here (`V4L2_CTRL_FLAG_*`).
pub mod flags {
    /// The control is permanently disabled.
    pub const DISABLED: u32 = 0x0001;
    /// Read-only.
    pub const READ_ONLY: u32 = 0x0004;
    /// Currently has no effect (e.g. manual exposure while auto is on).
    pub const INACTIVE: u32 = 0x0010;
    /// Write-only (buttons).
    pub const WRITE_ONLY: u32 = 0x0040;
}

/// The type of a control (`V4L2_CTRL_TYPE_*`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControlKind {
    /// 32-bit integer.
    Integer,
    /// Boolean.
    Boolean,
    /// Menu of named items.
    Menu,
    /// Button (write-only trigger).
    Button,
    /// 64-bit integer.
    Integer64,
    /// Class marker, not a control.
    Class,
    /// Menu of integers.
    IntegerMenu,
    /// Any other type (strings, bitmasks, compound controls).
    Other(u32),
}

impl ControlKind {
    /// Maps a `V4L2_CTRL_TYPE_*` value.
    #[must_use]
    pub const fn from_raw(raw: u32) -> Self {
        match raw {
            1 => Self::Integer,
            2 => Self::Boolean,
            3 => Self::Menu,
            4 => Self::Button,
            5 => Self::Integer64,
            6 => Self::Class,
            9 => Self::IntegerMenu,
            other => Self::Other(other),
        }
    }

    /// Whether `VIDIOC_G_CTRL` / `VIDIOC_S_CTRL` can carry its value.
    #[must_use]
    pub const fn is_scalar(self) -> bool {
        matches!(
            self,
            Self::Integer | Self::Boolean | Self::Menu | Self::Button | Self::IntegerMenu
        )
    }
}

/// One control as the driver describes it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ControlDesc {
    /// V4L2 control ID.
    pub id: u32,
    /// The driver's name (`Focus, Absolute`).
    pub name: String,
    /// Type.
    pub kind: ControlKind,
    /// Minimum.
    pub min: i64,
    /// Maximum.
    pub max: i64,
    /// Step (at least 1 for integers).
    pub step: u64,
    /// Default.
    pub default: i64,
    /// `V4L2_CTRL_FLAG_*`.
    pub flags: u32,
}

impl ControlDesc {
    /// The `v4l2-ctl` spelling of the driver's name (`focus_absolute`).
    #[must_use]
    pub fn key(&self) -> String {
        control_key(&self.name)
    }

    /// Whether the backend can write it.
    #[must_use]
    pub const fn writable(&self) -> bool {
        self.flags & (flags::DISABLED | flags::READ_ONLY) == 0
    }
}

/// Turns a driver's control name into the `v4l2-ctl` spelling: lower-case alphanumerics,
/// every other run of characters one `_`, none at either end.
#[must_use]
pub fn control_key(name: &str) -> String {
    let mut key = String::with_capacity(name.len());
    let mut pending_underscore = false;
    for c in name.chars() {
        if c.is_ascii_alphanumeric() {
            if pending_underscore {
                key.push('_');
            }
            pending_underscore = false;
            key.push(c.to_ascii_lowercase());
        } else if !key.is_empty() {
            pending_underscore = true;
        }
    }
    key
}

/// The device side of control handling (`VIDIOC_G_CTRL` / `VIDIOC_S_CTRL`).
pub trait ControlIo {
    /// Reads a control's current value.
    ///
    /// # Errors
    /// The ioctl's error.
    fn get(&mut self, id: u32) -> io::Result<i32>;
    /// Writes a control.
    ///
    /// # Errors
    /// The ioctl's error.
    fn set(&mut self, id: u32, value: i32) -> io::Result<()>;
}

/// Why a control operation failed.
#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    /// The control the configuration names does not exist.
    #[error("the device has no control named {wanted}; set [camera] sweep-control to one of: {}", available.join(", "))]
    Missing {
        /// The configured name.
        wanted: String,
        /// Every control the driver reports (`v4l2-ctl` spelling).
        available: Vec<String>,
    },
    /// The swept control is not an integer the backend can drive.
    #[error("the control {key} is a {kind:?} control; the sweep needs an integer control")]
    NotInteger {
        /// Control name.
        key: String,
        /// Its type.
        kind: ControlKind,
    },
    /// A value outside the driver's range or off its step grid.
    #[error("{value} is not a valid {key} value: the driver accepts {range}")]
    OutOfRange {
        /// Control name.
        key: String,
        /// Requested value.
        value: i32,
        /// The driver's range.
        range: ControlRange,
    },
    /// The ioctl failed.
    #[error("setting {key} to {value} failed: {source}")]
    Set {
        /// Control name.
        key: String,
        /// Requested value.
        value: i32,
        /// The OS error.
        source: io::Error,
    },
    /// Reading a control failed.
    #[error("reading {key} failed: {source}")]
    Get {
        /// Control name.
        key: String,
        /// The OS error.
        source: io::Error,
    },
    /// The driver accepted a value but reports another one.
    #[error("{key} was set to {wanted} but reads back {got}; the driver does not honour it")]
    ReadBack {
        /// Control name.
        key: String,
        /// Requested value.
        wanted: i32,
        /// Value read back.
        got: i32,
    },
}

impl ControlError {
    /// The OS error underneath, when there is one (to detect ENODEV).
    #[must_use]
    pub fn os_error(&self) -> Option<&io::Error> {
        match self {
            Self::Set { source, .. } | Self::Get { source, .. } => Some(source),
            _ => None,
        }
    }
}

/// The swept control, resolved against the driver's list.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SweepControl {
    /// V4L2 ID.
    pub id: u32,
    /// Name (`v4l2-ctl` spelling).
    pub key: String,
    /// The driver's range.
    pub range: ControlRange,
}

/// Finds the control `wanted` (a `v4l2-ctl` spelling, or a `0x…` ID) in `descs`.
///
/// # Errors
/// [`ControlError::Missing`] listing every control the driver reports, or
/// [`ControlError::NotInteger`].
pub fn resolve_sweep(descs: &[ControlDesc], wanted: &str) -> Result<SweepControl, ControlError> {
    let by_id = wanted
        .strip_prefix("0x")
        .and_then(|hex| u32::from_str_radix(hex, 16).ok());
    let found = descs
        .iter()
        .filter(|d| d.kind != ControlKind::Class)
        .find(|d| Some(d.id) == by_id || d.key() == control_key(wanted));
    let Some(desc) = found else {
        return Err(ControlError::Missing {
            wanted: wanted.to_owned(),
            available: descs
                .iter()
                .filter(|d| d.kind != ControlKind::Class)
                .map(ControlDesc::key)
                .collect(),
        });
    };
    if !matches!(
        desc.kind,
        ControlKind::Integer | ControlKind::IntegerMenu | ControlKind::Menu
    ) {
        return Err(ControlError::NotInteger {
            key: desc.key(),
            kind: desc.kind,
        });
    }
    let clamp =
        |v: i64| i32::try_from(v.clamp(i64::from(i32::MIN), i64::from(i32::MAX))).unwrap_or(0);
    Ok(SweepControl {
        id: desc.id,
        key: desc.key(),
        range: ControlRange {
            min: clamp(desc.min),
            max: clamp(desc.max),
            step: i32::try_from(desc.step.max(1)).unwrap_or(i32::MAX),
            default: clamp(desc.default),
        },
    })
}

/// A control value to restore.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Saved {
    id: u32,
    key: String,
    value: i32,
}

/// Every control the backend changed, with its value from before the first change.
///
/// Originals are recorded once per control, so re-locking after a reopen (when the device
/// may still hold the backend's own values) never overwrites them.
#[derive(Debug, Clone, Default)]
pub struct ControlState {
    saved: Vec<Saved>,
    /// The last value set on the swept control (re-applied after a reopen).
    pub last_sweep_value: Option<i32>,
}

impl ControlState {
    /// Nothing changed yet.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// IDs and names of the controls that will be restored, in change order.
    #[must_use]
    pub fn changed(&self) -> Vec<(u32, String)> {
        self.saved.iter().map(|s| (s.id, s.key.clone())).collect()
    }

    fn remember(
        &mut self,
        io: &mut dyn ControlIo,
        id: u32,
        key: &str,
    ) -> Result<i32, ControlError> {
        let current = io.get(id).map_err(|source| ControlError::Get {
            key: key.to_owned(),
            source,
        })?;
        if !self.saved.iter().any(|s| s.id == id) {
            self.saved.push(Saved {
                id,
                key: key.to_owned(),
                value: current,
            });
        }
        Ok(current)
    }

    /// Records the originals of every control [`ControlState::lock`] and the sweep will
    /// change, before streaming starts. `uvcvideo` rewrites its cached controls when a
    /// C920 starts streaming (its `RESTORE_CTRLS_ON_INIT` quirk), in control order: the
    /// auto-exposure mode before the exposure time, which the camera refuses while the mode
    /// is automatic, and the rewrite then leaves the controls after it cached at values the
    /// camera does not have. Read after STREAMON, those would be restored at close
    /// (autofocus left off).
    ///
    /// # Errors
    /// [`ControlError::Get`] when a present control cannot be read.
    pub fn remember_originals(
        &mut self,
        io: &mut dyn ControlIo,
        descs: &[ControlDesc],
        sweep_id: u32,
    ) -> Result<(), ControlError> {
        for id in [
            ids::FOCUS_AUTO,
            ids::AUTO_WHITE_BALANCE,
            ids::EXPOSURE_AUTO,
            ids::EXPOSURE_ABSOLUTE,
            sweep_id,
        ] {
            if let Some(desc) = descs.iter().find(|d| d.id == id && d.writable()) {
                self.remember(io, id, &desc.key())?;
            }
        }
        Ok(())
    }

    /// Sets a control, recording its original first, and checks the read-back.
    ///
    /// # Errors
    /// [`ControlError`] when the ioctl fails or the read-back differs.
    pub fn set_checked(
        &mut self,
        io: &mut dyn ControlIo,
        id: u32,
        key: &str,
        value: i32,
    ) -> Result<i32, ControlError> {
        self.remember(io, id, key)?;
        io.set(id, value).map_err(|source| ControlError::Set {
            key: key.to_owned(),
            value,
            source,
        })?;
        let got = io.get(id).map_err(|source| ControlError::Get {
            key: key.to_owned(),
            source,
        })?;
        if got != value {
            return Err(ControlError::ReadBack {
                key: key.to_owned(),
                wanted: value,
                got,
            });
        }
        Ok(got)
    }

    /// Locks autofocus off, white balance manual and exposure manual (current or configured
    /// value), for the controls the device has. Returns one log line per control handled.
    ///
    /// # Errors
    /// [`ControlError`] when a present control cannot be locked.
    pub fn lock(
        &mut self,
        io: &mut dyn ControlIo,
        descs: &[ControlDesc],
        exposure: ExposureSetting,
    ) -> Result<Vec<String>, ControlError> {
        let mut log = Vec::new();
        let find = |id: u32| descs.iter().find(|d| d.id == id && d.writable());
        for (id, value) in [(ids::FOCUS_AUTO, 0), (ids::AUTO_WHITE_BALANCE, 0)] {
            if let Some(desc) = find(id) {
                self.set_checked(io, id, &desc.key(), value)?;
                log.push(format!("{} locked at {value}", desc.key()));
            }
        }
        if let Some(desc) = find(ids::EXPOSURE_AUTO) {
            self.set_checked(io, desc.id, &desc.key(), ids::EXPOSURE_MANUAL)?;
            log.push(format!("{} locked at manual", desc.key()));
        }
        if let Some(desc) = find(ids::EXPOSURE_ABSOLUTE) {
            let key = desc.key();
            let value = match exposure {
                ExposureSetting::LockCurrent => self.remember(io, desc.id, &key)?,
                ExposureSetting::Fixed(v) => {
                    let range = ControlRange {
                        min: i32::try_from(desc.min).unwrap_or(i32::MIN),
                        max: i32::try_from(desc.max).unwrap_or(i32::MAX),
                        step: i32::try_from(desc.step.max(1)).unwrap_or(1),
                        default: i32::try_from(desc.default).unwrap_or(0),
                    };
                    check_range(&key, v, range)?;
                    v
                }
            };
            self.set_checked(io, desc.id, &key, value)?;
            log.push(format!("{key} locked at {value}"));
        }
        Ok(log)
    }

    /// Sets the swept control within its range and returns the read-back value.
    ///
    /// # Errors
    /// [`ControlError::OutOfRange`] off the driver's grid, or the set/read-back failure.
    pub fn set_sweep(
        &mut self,
        io: &mut dyn ControlIo,
        sweep: &SweepControl,
        value: i32,
    ) -> Result<i32, ControlError> {
        check_range(&sweep.key, value, sweep.range)?;
        let got = self.set_checked(io, sweep.id, &sweep.key, value)?;
        self.last_sweep_value = Some(got);
        Ok(got)
    }

    /// Writes every original back, last changed first. Returns the failures (best effort:
    /// a failure does not stop the others).
    pub fn restore(&mut self, io: &mut dyn ControlIo) -> Vec<ControlError> {
        let mut failures = Vec::new();
        for saved in self.saved.iter().rev() {
            if let Err(source) = io.set(saved.id, saved.value) {
                failures.push(ControlError::Set {
                    key: saved.key.clone(),
                    value: saved.value,
                    source,
                });
            }
        }
        if failures.is_empty() {
            self.saved.clear();
        }
        failures
    }
}

fn check_range(key: &str, value: i32, range: ControlRange) -> Result<(), ControlError> {
    let step = i64::from(range.step.max(1));
    let off_grid = (i64::from(value) - i64::from(range.min)) % step != 0;
    if value < range.min || value > range.max || off_grid {
        return Err(ControlError::OutOfRange {
            key: key.to_owned(),
            value,
            range,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;

    /// A device whose controls are a map; `sticky` IDs ignore writes (read back unchanged).
    #[derive(Default)]
    struct FakeIo {
        values: BTreeMap<u32, i32>,
        sticky: Vec<u32>,
        writes: Vec<(u32, i32)>,
    }

    impl ControlIo for FakeIo {
        fn get(&mut self, id: u32) -> io::Result<i32> {
            self.values
                .get(&id)
                .copied()
                .ok_or_else(|| io::Error::from_raw_os_error(libc::EINVAL))
        }
        fn set(&mut self, id: u32, value: i32) -> io::Result<()> {
            self.writes.push((id, value));
            if !self.sticky.contains(&id) {
                self.values.insert(id, value);
            }
            Ok(())
        }
    }

    fn desc(id: u32, name: &str, kind: ControlKind, min: i64, max: i64, step: u64) -> ControlDesc {
        ControlDesc {
            id,
            name: name.to_owned(),
            kind,
            min,
            max,
            step,
            default: min,
            flags: 0,
        }
    }

    fn c920() -> Vec<ControlDesc> {
        vec![
            desc(0x0098_0001, "User Controls", ControlKind::Class, 0, 0, 0),
            desc(
                ids::BRIGHTNESS,
                "Brightness",
                ControlKind::Integer,
                0,
                255,
                1,
            ),
            desc(
                ids::AUTO_WHITE_BALANCE,
                "White Balance, Automatic",
                ControlKind::Boolean,
                0,
                1,
                1,
            ),
            desc(
                ids::EXPOSURE_AUTO,
                "Auto Exposure",
                ControlKind::Menu,
                0,
                3,
                1,
            ),
            desc(
                ids::EXPOSURE_ABSOLUTE,
                "Exposure Time, Absolute",
                ControlKind::Integer,
                3,
                2047,
                1,
            ),
            desc(
                ids::FOCUS_ABSOLUTE,
                "Focus, Absolute",
                ControlKind::Integer,
                0,
                250,
                5,
            ),
            desc(
                ids::FOCUS_AUTO,
                "Focus, Automatic Continuous",
                ControlKind::Boolean,
                0,
                1,
                1,
            ),
        ]
    }

    fn c920_io() -> FakeIo {
        let mut io = FakeIo::default();
        io.values.extend([
            (ids::BRIGHTNESS, 128),
            (ids::AUTO_WHITE_BALANCE, 1),
            (ids::EXPOSURE_AUTO, 3),
            (ids::EXPOSURE_ABSOLUTE, 250),
            (ids::FOCUS_ABSOLUTE, 30),
            (ids::FOCUS_AUTO, 1),
        ]);
        io
    }

    #[test]
    fn keys_follow_the_v4l2_ctl_spelling() {
        assert_eq!(
            control_key("Focus, Automatic Continuous"),
            "focus_automatic_continuous"
        );
        assert_eq!(control_key("Focus, Auto"), "focus_auto");
        assert_eq!(
            control_key("Inject V4L2_BUF_FLAG_ERROR"),
            "inject_v4l2_buf_flag_error"
        );
        assert_eq!(
            control_key("  Percentage of Dropped Buffers "),
            "percentage_of_dropped_buffers"
        );
        assert_eq!(control_key("U8 2x3x4x5 Array"), "u8_2x3x4x5_array");
    }

    #[test]
    fn missing_control_names_it_and_lists_the_others_without_classes() {
        let descs = vec![
            desc(0x0098_0001, "User Controls", ControlKind::Class, 0, 0, 0),
            desc(
                ids::BRIGHTNESS,
                "Brightness",
                ControlKind::Integer,
                0,
                255,
                1,
            ),
            desc(0x0098_0901, "Contrast", ControlKind::Integer, 0, 255, 1),
        ];
        let err = resolve_sweep(&descs, "focus_absolute").unwrap_err();
        let text = err.to_string();
        assert!(text.contains("no control named focus_absolute"), "{text}");
        assert!(text.ends_with("one of: brightness, contrast"), "{text}");
        assert_eq!(
            resolve_sweep(&descs, "brightness").unwrap().id,
            ids::BRIGHTNESS
        );
        assert_eq!(resolve_sweep(&descs, "0x00980901").unwrap().key, "contrast");
        assert!(matches!(
            resolve_sweep(&[desc(7, "Mute", ControlKind::Boolean, 0, 1, 1)], "mute"),
            Err(ControlError::NotInteger { .. })
        ));
    }

    #[test]
    fn originals_read_before_streaming_survive_a_driver_cache_gone_stale_at_stream_start() {
        let descs = c920();
        let mut io = c920_io();
        let before = io.values.clone();
        let sweep = resolve_sweep(&descs, "focus_absolute").unwrap();
        let mut state = ControlState::new();
        state.remember_originals(&mut io, &descs, sweep.id).unwrap();
        // STREAMON: the driver's failed control rewrite leaves autofocus and the focus
        // cached at stale values.
        io.values.insert(ids::FOCUS_AUTO, 0);
        io.values.insert(ids::FOCUS_ABSOLUTE, 40);
        state
            .lock(&mut io, &descs, ExposureSetting::LockCurrent)
            .unwrap();
        state.set_sweep(&mut io, &sweep, 125).unwrap();
        assert!(state.restore(&mut io).is_empty());
        assert_eq!(io.values, before, "the pre-stream originals come back");
    }

    #[test]
    fn lock_then_sweep_then_restore_returns_every_control_to_its_original() {
        let descs = c920();
        let mut io = c920_io();
        let before = io.values.clone();
        let mut state = ControlState::new();
        let log = state
            .lock(&mut io, &descs, ExposureSetting::LockCurrent)
            .unwrap();
        assert_eq!(log.len(), 4, "{log:?}");
        assert_eq!(io.values[&ids::FOCUS_AUTO], 0);
        assert_eq!(io.values[&ids::AUTO_WHITE_BALANCE], 0);
        assert_eq!(io.values[&ids::EXPOSURE_AUTO], ids::EXPOSURE_MANUAL);
        assert_eq!(io.values[&ids::EXPOSURE_ABSOLUTE], 250);

        let sweep = resolve_sweep(&descs, "focus_absolute").unwrap();
        assert_eq!(
            sweep.range,
            ControlRange {
                min: 0,
                max: 250,
                step: 5,
                default: 0
            }
        );
        assert_eq!(state.set_sweep(&mut io, &sweep, 125).unwrap(), 125);
        assert!(matches!(
            state.set_sweep(&mut io, &sweep, 127),
            Err(ControlError::OutOfRange { .. })
        ));
        assert!(state.set_sweep(&mut io, &sweep, 255).is_err());

        // A reopen re-locks while the device still holds our values: originals survive.
        state
            .lock(&mut io, &descs, ExposureSetting::LockCurrent)
            .unwrap();
        assert!(state.restore(&mut io).is_empty());
        assert_eq!(io.values, before);
        // Exposure time is restored before auto exposure is switched back on.
        let order: Vec<u32> = io.writes.iter().rev().take(5).map(|w| w.0).collect();
        assert_eq!(
            order,
            vec![
                ids::FOCUS_AUTO,
                ids::AUTO_WHITE_BALANCE,
                ids::EXPOSURE_AUTO,
                ids::EXPOSURE_ABSOLUTE,
                ids::FOCUS_ABSOLUTE
            ]
        );
    }

    #[test]
    fn fixed_exposure_is_range_checked_and_read_back_mismatch_is_an_error() {
        let descs = c920();
        let mut io = c920_io();
        let mut state = ControlState::new();
        assert!(matches!(
            state.lock(&mut io, &descs, ExposureSetting::Fixed(5000)),
            Err(ControlError::OutOfRange { .. })
        ));
        state
            .lock(&mut io, &descs, ExposureSetting::Fixed(100))
            .unwrap();
        assert_eq!(io.values[&ids::EXPOSURE_ABSOLUTE], 100);

        io.sticky.push(ids::FOCUS_ABSOLUTE);
        let sweep = resolve_sweep(&descs, "focus_absolute").unwrap();
        let err = state.set_sweep(&mut io, &sweep, 100).unwrap_err();
        assert!(err.to_string().contains("reads back 30"), "{err}");
    }

    #[test]
    fn absent_and_read_only_locks_are_skipped() {
        let mut descs = vec![desc(
            ids::BRIGHTNESS,
            "Brightness",
            ControlKind::Integer,
            0,
            255,
            1,
        )];
        let mut ro = desc(
            ids::FOCUS_AUTO,
            "Focus, Auto",
            ControlKind::Boolean,
            0,
            1,
            1,
        );
        ro.flags = flags::READ_ONLY;
        descs.push(ro);
        let mut io = c920_io();
        let mut state = ControlState::new();
        assert!(state
            .lock(&mut io, &descs, ExposureSetting::LockCurrent)
            .unwrap()
            .is_empty());
        assert!(io.writes.is_empty());
        assert!(state.changed().is_empty());
    }
}
