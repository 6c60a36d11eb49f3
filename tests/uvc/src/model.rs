//! What the emulated camera is: its USB identity, its formats, and its controls with their
//! UVC semantics (ranges, the auto modes that lock the manual ones, the error code of the
//! last refused request). Free of I/O: [`Controls::request`] answers one class request.

use crate::descriptors::{CAMERA_TERMINAL_ID, CONTROL_INTERFACE, PROCESSING_UNIT_ID};

/// One frame size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Size {
    /// Pixels per row.
    pub width: u32,
    /// Rows.
    pub height: u32,
}

/// A pixel format the camera streams.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Encoding {
    /// Uncompressed YUY2 (4:2:2, BT.601 limited range).
    Yuyv,
    /// Motion JPEG (baseline JPEG per frame, full-range BT.601).
    Mjpeg,
}

/// The camera's identity and formats.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CameraModel {
    /// USB vendor id.
    pub vendor_id: u16,
    /// USB product id.
    pub product_id: u16,
    /// Product string.
    pub product: String,
    /// Serial number string.
    pub serial: String,
    /// Formats, in format-index order.
    pub encodings: Vec<Encoding>,
    /// Frame sizes, every format offers each (frame index order).
    pub sizes: Vec<Size>,
    /// Frame intervals, 100 ns units, default first.
    pub intervals_100ns: Vec<u32>,
}

impl Default for CameraModel {
    /// A Logitech C920's identity (so the shipped udev rules match it), YUYV and MJPEG at
    /// 640×480 and 320×240, 30/15/10/5 fps.
    fn default() -> Self {
        Self {
            vendor_id: 0x046d,
            product_id: 0x082d,
            product: "focusd emulated C920".into(),
            serial: "FOCUSD0001".into(),
            encodings: vec![Encoding::Yuyv, Encoding::Mjpeg],
            sizes: vec![
                Size {
                    width: 640,
                    height: 480,
                },
                Size {
                    width: 320,
                    height: 240,
                },
            ],
            intervals_100ns: vec![333_333, 666_666, 1_000_000, 2_000_000],
        }
    }
}

/// UVC class request codes (`bRequest`).
pub mod request {
    /// `SET_CUR`.
    pub const SET_CUR: u8 = 0x01;
    /// `GET_CUR`.
    pub const GET_CUR: u8 = 0x81;
    /// `GET_MIN`.
    pub const GET_MIN: u8 = 0x82;
    /// `GET_MAX`.
    pub const GET_MAX: u8 = 0x83;
    /// `GET_RES`.
    pub const GET_RES: u8 = 0x84;
    /// `GET_LEN`.
    pub const GET_LEN: u8 = 0x85;
    /// `GET_INFO`.
    pub const GET_INFO: u8 = 0x86;
    /// `GET_DEF`.
    pub const GET_DEF: u8 = 0x87;
}

/// UVC request error codes (`VC_REQUEST_ERROR_CODE_CONTROL`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum ErrorCode {
    /// No error.
    None = 0,
    /// Wrong state: a manual control while its auto mode is on.
    WrongState = 0x02,
    /// Out of range.
    OutOfRange = 0x04,
    /// No such unit or terminal.
    InvalidUnit = 0x05,
    /// No such control.
    InvalidControl = 0x06,
    /// No such request.
    InvalidRequest = 0x07,
}

/// Which control a request addresses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ControlId {
    /// `CT_AE_MODE_CONTROL` (bitmap: 1 manual, 8 aperture priority).
    AutoExposureMode,
    /// `CT_EXPOSURE_TIME_ABSOLUTE_CONTROL`, 100 µs units.
    ExposureAbsolute,
    /// `CT_FOCUS_ABSOLUTE_CONTROL`.
    FocusAbsolute,
    /// `CT_FOCUS_AUTO_CONTROL`.
    FocusAuto,
    /// `PU_BRIGHTNESS_CONTROL`.
    Brightness,
    /// `PU_WHITE_BALANCE_TEMPERATURE_CONTROL`, kelvin.
    WhiteBalanceTemperature,
    /// `PU_WHITE_BALANCE_TEMPERATURE_AUTO_CONTROL`.
    WhiteBalanceAuto,
}

impl ControlId {
    /// The control addressed by `entity` and selector `cs`.
    #[must_use]
    pub fn from_address(entity: u8, cs: u8) -> Option<Self> {
        Some(match (entity, cs) {
            (CAMERA_TERMINAL_ID, 0x02) => Self::AutoExposureMode,
            (CAMERA_TERMINAL_ID, 0x04) => Self::ExposureAbsolute,
            (CAMERA_TERMINAL_ID, 0x06) => Self::FocusAbsolute,
            (CAMERA_TERMINAL_ID, 0x08) => Self::FocusAuto,
            (PROCESSING_UNIT_ID, 0x02) => Self::Brightness,
            (PROCESSING_UNIT_ID, 0x0A) => Self::WhiteBalanceTemperature,
            (PROCESSING_UNIT_ID, 0x0B) => Self::WhiteBalanceAuto,
            _ => return None,
        })
    }
}

/// One control's range and value.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Control {
    /// Which one.
    pub id: ControlId,
    /// Bytes on the wire.
    pub size: usize,
    /// Signed on the wire.
    pub signed: bool,
    /// Minimum (for the exposure mode bitmap: the manual mode).
    pub min: i32,
    /// Maximum.
    pub max: i32,
    /// Step (for the exposure mode bitmap: the supported modes).
    pub res: i32,
    /// Default (what the camera powers up with).
    pub def: i32,
    /// Current value.
    pub cur: i32,
}

/// A request the camera refused: the endpoint stalls and the error code is kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Refused(pub ErrorCode);

/// What a `SET_CUR` did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Change {
    /// The control.
    pub id: ControlId,
    /// Its value before.
    pub from: i32,
    /// Its value now.
    pub to: i32,
}

/// Every control of the camera, powered up at their defaults.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Controls {
    controls: Vec<Control>,
    last_error: ErrorCode,
}

impl Controls {
    /// Controls at power-up: autofocus, auto exposure (aperture priority) and auto white
    /// balance on, as a C920 starts; the focus range is the lens's.
    #[must_use]
    pub fn new(focus: focusd_core::device::ControlRange) -> Self {
        let c = |id, size, signed, min, max, res, def| Control {
            id,
            size,
            signed,
            min,
            max,
            res,
            def,
            cur: def,
        };
        Self {
            controls: vec![
                c(ControlId::AutoExposureMode, 1, false, 1, 8, 0b1001, 8),
                c(ControlId::ExposureAbsolute, 4, false, 3, 2047, 1, 250),
                c(
                    ControlId::FocusAbsolute,
                    2,
                    false,
                    focus.min,
                    focus.max,
                    focus.step.max(1),
                    focus.default,
                ),
                c(ControlId::FocusAuto, 1, false, 0, 1, 1, 1),
                c(ControlId::Brightness, 2, true, 0, 255, 1, 128),
                c(
                    ControlId::WhiteBalanceTemperature,
                    2,
                    false,
                    2000,
                    6500,
                    1,
                    4000,
                ),
                c(ControlId::WhiteBalanceAuto, 1, false, 0, 1, 1, 1),
            ],
            last_error: ErrorCode::None,
        }
    }

    /// The control `id`.
    ///
    /// # Panics
    /// Never: every [`ControlId`] is present.
    #[must_use]
    pub fn get(&self, id: ControlId) -> Control {
        *self
            .controls
            .iter()
            .find(|c| c.id == id)
            .expect("every control id is present")
    }

    fn value(&self, id: ControlId) -> i32 {
        self.get(id).cur
    }

    /// Whether `id` is a manual control its auto mode holds now.
    #[must_use]
    pub fn held_by_auto(&self, id: ControlId) -> bool {
        match id {
            ControlId::FocusAbsolute => self.value(ControlId::FocusAuto) != 0,
            // Manual (1) and shutter priority (4) let the exposure time be set.
            ControlId::ExposureAbsolute => {
                !matches!(self.value(ControlId::AutoExposureMode), 1 | 4)
            }
            ControlId::WhiteBalanceTemperature => self.value(ControlId::WhiteBalanceAuto) != 0,
            _ => false,
        }
    }

    /// The error code of the last refused request (what `VC_REQUEST_ERROR_CODE_CONTROL`
    /// reads).
    #[must_use]
    pub fn last_error(&self) -> ErrorCode {
        self.last_error
    }

    /// Answers one class request to `entity` (the camera terminal, the processing unit, or
    /// 0 with selector 2: the error code) with `data` for `SET_CUR`. Returns the reply data
    /// and, for an accepted `SET_CUR`, the change.
    ///
    /// # Errors
    /// [`Refused`] with the code the camera keeps: an unknown entity, control or request,
    /// a value out of range, a manual control while its auto mode is on.
    pub fn request(
        &mut self,
        entity: u8,
        selector: u8,
        code: u8,
        data: &[u8],
    ) -> Result<(Vec<u8>, Option<Change>), Refused> {
        let result = self.answer(entity, selector, code, data);
        self.last_error = match &result {
            Ok(_) => ErrorCode::None,
            Err(Refused(e)) => *e,
        };
        result
    }

    fn answer(
        &mut self,
        entity: u8,
        selector: u8,
        code: u8,
        data: &[u8],
    ) -> Result<(Vec<u8>, Option<Change>), Refused> {
        if entity == 0 && selector == 0x02 {
            // The request error code: the one before this request.
            return match code {
                request::GET_CUR => Ok((vec![self.last_error as u8], None)),
                request::GET_INFO => Ok((vec![0x01], None)),
                _ => Err(Refused(ErrorCode::InvalidRequest)),
            };
        }
        if entity != CAMERA_TERMINAL_ID && entity != PROCESSING_UNIT_ID {
            return Err(Refused(ErrorCode::InvalidUnit));
        }
        let id =
            ControlId::from_address(entity, selector).ok_or(Refused(ErrorCode::InvalidControl))?;
        let c = self.get(id);
        let encode = |v: i32| v.to_le_bytes()[..c.size].to_vec();
        let reply = match code {
            request::GET_CUR => encode(c.cur),
            request::GET_MIN => encode(c.min),
            request::GET_MAX => encode(c.max),
            request::GET_RES => encode(c.res),
            request::GET_DEF => encode(c.def),
            request::GET_LEN => u16::try_from(c.size).unwrap_or(0).to_le_bytes().to_vec(),
            request::GET_INFO => {
                // GET and SET supported; D2: disabled by its auto mode; D3: auto-update.
                let mut info = 0x03;
                if self.held_by_auto(id) {
                    info |= 0x04 | 0x08;
                }
                vec![info]
            }
            request::SET_CUR => return self.set(c, data).map(|change| (Vec::new(), Some(change))),
            _ => return Err(Refused(ErrorCode::InvalidRequest)),
        };
        Ok((reply, None))
    }

    fn set(&mut self, c: Control, data: &[u8]) -> Result<Change, Refused> {
        if data.len() != c.size {
            return Err(Refused(ErrorCode::OutOfRange));
        }
        let mut bytes = [0u8; 4];
        bytes[..c.size].copy_from_slice(data);
        let mut v = i32::from_le_bytes(bytes);
        if c.signed && c.size < 4 {
            let shift = 32 - 8 * u32::try_from(c.size).unwrap_or(4);
            v = (v << shift) >> shift;
        }
        if self.held_by_auto(c.id) {
            return Err(Refused(ErrorCode::WrongState));
        }
        let valid = if c.id == ControlId::AutoExposureMode {
            v.count_ones() == 1 && v & c.res != 0
        } else {
            (c.min..=c.max).contains(&v)
        };
        if !valid {
            return Err(Refused(ErrorCode::OutOfRange));
        }
        if c.id != ControlId::AutoExposureMode && c.res > 1 {
            v = c.min + (v - c.min + c.res / 2) / c.res * c.res;
            v = v.min(c.max);
        }
        if let Some(slot) = self.controls.iter_mut().find(|x| x.id == c.id) {
            slot.cur = v;
        }
        Ok(Change {
            id: c.id,
            from: c.cur,
            to: v,
        })
    }
}

/// `wIndex` of a request to the control interface: the entity in the high byte.
#[must_use]
pub fn entity_of(w_index: u16) -> Option<u8> {
    let [interface, entity] = w_index.to_le_bytes();
    (interface == CONTROL_INTERFACE).then_some(entity)
}

#[cfg(test)]
mod tests {
    use super::*;
    use focusd_core::device::ControlRange;

    fn controls() -> Controls {
        Controls::new(ControlRange {
            min: 0,
            max: 250,
            step: 5,
            default: 0,
        })
    }

    #[test]
    fn manual_controls_are_refused_while_their_auto_mode_is_on() {
        let mut c = controls();
        let r = c.request(
            CAMERA_TERMINAL_ID,
            0x06,
            request::SET_CUR,
            &100u16.to_le_bytes(),
        );
        assert_eq!(r, Err(Refused(ErrorCode::WrongState)));
        assert_eq!(
            c.request(0, 0x02, request::GET_CUR, &[])
                .expect("error code")
                .0,
            vec![0x02]
        );
        let info = c
            .request(CAMERA_TERMINAL_ID, 0x06, request::GET_INFO, &[])
            .expect("info")
            .0;
        assert_eq!(info[0] & 0x04, 0x04, "disabled by autofocus");
        c.request(CAMERA_TERMINAL_ID, 0x08, request::SET_CUR, &[0])
            .expect("autofocus off");
        let (_, change) = c
            .request(
                CAMERA_TERMINAL_ID,
                0x06,
                request::SET_CUR,
                &102u16.to_le_bytes(),
            )
            .expect("focus set");
        assert_eq!(
            change,
            Some(Change {
                id: ControlId::FocusAbsolute,
                from: 0,
                to: 100
            }),
            "snapped to the step"
        );
        assert_eq!(
            c.request(CAMERA_TERMINAL_ID, 0x06, request::GET_CUR, &[])
                .expect("cur")
                .0,
            100u16.to_le_bytes().to_vec()
        );
    }

    #[test]
    fn ranges_modes_and_unknown_addresses() {
        let mut c = controls();
        assert_eq!(
            c.request(CAMERA_TERMINAL_ID, 0x02, request::SET_CUR, &[2]),
            Err(Refused(ErrorCode::OutOfRange)),
            "full auto is not among the modes"
        );
        c.request(CAMERA_TERMINAL_ID, 0x02, request::SET_CUR, &[1])
            .expect("manual");
        assert_eq!(
            c.request(
                CAMERA_TERMINAL_ID,
                0x04,
                request::SET_CUR,
                &5000u32.to_le_bytes()
            ),
            Err(Refused(ErrorCode::OutOfRange))
        );
        c.request(
            CAMERA_TERMINAL_ID,
            0x04,
            request::SET_CUR,
            &300u32.to_le_bytes(),
        )
        .expect("exposure");
        assert_eq!(c.get(ControlId::ExposureAbsolute).cur, 300);
        assert_eq!(
            c.request(7, 0x02, request::GET_CUR, &[]),
            Err(Refused(ErrorCode::InvalidUnit))
        );
        assert_eq!(
            c.request(PROCESSING_UNIT_ID, 0x30, request::GET_CUR, &[]),
            Err(Refused(ErrorCode::InvalidControl))
        );
        assert_eq!(
            c.request(PROCESSING_UNIT_ID, 0x02, request::GET_LEN, &[])
                .expect("len")
                .0,
            vec![2, 0]
        );
        assert_eq!(entity_of(0x0200), Some(2));
        assert_eq!(entity_of(0x0201), None);
    }
}
