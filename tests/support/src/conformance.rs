//! The contract of the device traits, as checks every implementation must pass: the simulator
//! in its own tests, the V4L2 backend on the kernel's `vivid` driver in the qemu guest; the
//! Kinect V2 backend on a device (`depth_suite`).
//!
//! Each check returns `Err` with a sentence instead of panicking, so a program in a test guest
//! can report every check; tests assert `Ok`.

use std::time::Duration;

use focusd_core::clock::monotonic_nanos;
use focusd_core::device::{Camera, CameraError, DepthSensor};

/// A check's outcome: `Err` says what broke the contract.
pub type Check = Result<(), String>;

/// Bytes a frame buffer starts with, so a check can tell whether a frame was written.
const SENTINEL: u8 = 0xA5;

fn frame_buffer<C: Camera + ?Sized>(cam: &C) -> Vec<u8> {
    let info = cam.info();
    vec![SENTINEL; info.width as usize * info.height as usize * 3]
}

/// `info()` describes a usable camera: a size, a rate and a control range with a step.
///
/// # Errors
/// The first fact that is not.
pub fn camera_info_is_usable<C: Camera + ?Sized>(cam: &C) -> Check {
    let i = cam.info();
    if i.width == 0 || i.height == 0 {
        return Err(format!("info() reports a {}×{} image", i.width, i.height));
    }
    if !(i.fps.is_finite() && i.fps > 0.0) {
        return Err(format!("info() reports {} frames per second", i.fps));
    }
    let r = i.sweep_control;
    if r.min > r.max || r.step <= 0 {
        return Err(format!("info() reports the sweep control range {r}"));
    }
    if let Some(k) = i.intrinsics {
        if !k.is_usable() || (k.width, k.height) != (i.width, i.height) {
            return Err(format!(
                "info() reports intrinsics {k:?} for a {}×{} image",
                i.width, i.height
            ));
        }
    }
    Ok(())
}

/// After a control change, frames until `n` fresh ones (at most `n + 16`): timestamps and
/// sequence numbers increase, and every frame that is neither stale nor corrupt was written
/// into the buffer.
///
/// # Errors
/// What broke the contract.
pub fn frames_arrive_in_order_and_fill_the_buffer<C: Camera + ?Sized>(
    cam: &mut C,
    n: usize,
) -> Check {
    let r = cam.info().sweep_control;
    cam.set_sweep_control(r.min)
        .map_err(|e| format!("set_sweep_control({}) failed: {e}", r.min))?;
    let mut buf = frame_buffer(cam);
    let mut last: Option<(u64, u64)> = None;
    let mut written = 0;
    for i in 0..n + 16 {
        if written == n {
            return Ok(());
        }
        buf.fill(SENTINEL);
        let meta = cam
            .next_frame(&mut buf)
            .map_err(|e| format!("frame {i} failed: {e}"))?;
        if let Some((t, s)) = last {
            if meta.timestamp_nanos <= t || meta.sequence <= s {
                return Err(format!(
                    "frame {i} has timestamp {} and sequence {} after {t} and {s}",
                    meta.timestamp_nanos, meta.sequence
                ));
            }
        }
        last = Some((meta.timestamp_nanos, meta.sequence));
        if !meta.stale && !meta.corrupt {
            if buf.iter().all(|&b| b == SENTINEL) {
                return Err(format!(
                    "frame {i} is neither stale nor corrupt but was not written"
                ));
            }
            written += 1;
        }
    }
    if written < n {
        return Err(format!("only {written} of {} frames were fresh", n + 16));
    }
    Ok(())
}

/// The stale rule: after the camera kept exposing while nobody read (`idle`, several frame
/// periods), frames that began before `set_sweep_control` was called are reported stale and
/// leave the buffer as it was; frames that began after it returned are not stale.
///
/// # Errors
/// What broke the contract.
pub fn stale_frames_are_reported_and_left_unwritten<C: Camera + ?Sized>(
    cam: &mut C,
    idle: Duration,
) -> Check {
    let r = cam.info().sweep_control;
    cam.set_sweep_control(r.min)
        .map_err(|e| format!("set_sweep_control({}) failed: {e}", r.min))?;
    let mut buf = frame_buffer(cam);
    cam.next_frame(&mut buf)
        .map_err(|e| format!("first frame failed: {e}"))?;
    std::thread::sleep(idle);
    let before = monotonic_nanos();
    cam.set_sweep_control(r.max)
        .map_err(|e| format!("set_sweep_control({}) failed: {e}", r.max))?;
    let after = monotonic_nanos();
    let mut stale = 0;
    for i in 0..64 {
        buf.fill(SENTINEL);
        let meta = cam
            .next_frame(&mut buf)
            .map_err(|e| format!("frame {i} after the change failed: {e}"))?;
        let t = meta.timestamp_nanos;
        if t < before && !meta.stale {
            return Err(format!(
                "frame {i} began {} µs before the control change but is not reported stale",
                (before - t) / 1000
            ));
        }
        if t >= after && meta.stale {
            return Err(format!(
                "frame {i} began {} µs after the control change returned but is reported stale",
                (t - after) / 1000
            ));
        }
        if meta.stale {
            if buf.iter().any(|&b| b != SENTINEL) {
                return Err(format!("stale frame {i} was written into the buffer"));
            }
            stale += 1;
        } else if t >= after {
            return if stale > 0 {
                Ok(())
            } else {
                Err(format!(
                    "no frame was stale after {} ms without reading; the check needs queued frames",
                    idle.as_millis()
                ))
            };
        }
    }
    Err("no fresh frame within 64 frames of a control change".into())
}

/// Setting the control at its minimum, maximum and middle reads back a value within one step
/// of it, inside the range.
///
/// # Errors
/// What broke the contract.
pub fn controls_read_back_within_range<C: Camera + ?Sized>(cam: &mut C) -> Check {
    let r = cam.info().sweep_control;
    for want in [r.min, r.max, r.min + (r.max - r.min) / 2] {
        let got = cam
            .set_sweep_control(want)
            .map_err(|e| format!("set_sweep_control({want}) failed: {e}"))?;
        if got < r.min || got > r.max || (got - want).abs() > r.step {
            return Err(format!(
                "set_sweep_control({want}) read back {got}, outside range {r} or off by more than a step"
            ));
        }
    }
    Ok(())
}

/// A buffer of the wrong size is an error, not a panic or a partial write.
///
/// # Errors
/// What broke the contract.
pub fn a_wrong_buffer_is_an_error<C: Camera + ?Sized>(cam: &mut C) -> Check {
    let mut buf = frame_buffer(cam);
    buf.truncate(buf.len() - 3);
    match cam.next_frame(&mut buf) {
        Ok(_) => Err("next_frame accepted a buffer 3 bytes short".into()),
        Err(CameraError::Disconnected(e)) => Err(format!(
            "next_frame reported a disconnect for a short buffer: {e}"
        )),
        Err(_) => Ok(()),
    }
}

/// After `unplug` the camera reports `Disconnected`; `reopen` (retried up to 50 times, 100 ms
/// apart) brings it back and frames flow again.
///
/// # Errors
/// What broke the contract.
pub fn reopen_after_disconnect<C: Camera + ?Sized>(
    cam: &mut C,
    unplug: &mut dyn FnMut(&mut C),
) -> Check {
    unplug(cam);
    let mut buf = frame_buffer(cam);
    let mut disconnected = false;
    for _ in 0..16 {
        if let Err(CameraError::Disconnected(_)) = cam.next_frame(&mut buf) {
            disconnected = true;
            break;
        }
    }
    if !disconnected {
        return Err("no Disconnected error within 16 frames of the unplug".into());
    }
    reopen_within_50_tries(
        || cam.reopen(),
        |e| matches!(e, CameraError::Disconnected(_)),
        Duration::from_millis(100),
    )?;
    frames_arrive_in_order_and_fill_the_buffer(cam, 3).map_err(|e| format!("after the reopen: {e}"))
}

/// Calls `reopen` until it succeeds, pausing `pause` after each "still absent" error; any
/// other error, or 50 failures, breaks the contract.
fn reopen_within_50_tries<E: std::fmt::Display>(
    mut reopen: impl FnMut() -> Result<(), E>,
    still_absent: impl Fn(&E) -> bool,
    pause: Duration,
) -> Check {
    for _ in 0..50 {
        match reopen() {
            Ok(()) => return Ok(()),
            Err(e) if still_absent(&e) => std::thread::sleep(pause),
            Err(e) => {
                return Err(format!(
                    "reopen failed with something else than Disconnected: {e}"
                ))
            }
        }
    }
    Err("reopen did not succeed within 50 tries".into())
}

/// Every check of a camera that can be idle-queued and unplugged, in order; the first failure
/// is returned with the check's name.
///
/// # Errors
/// `(check name, what broke)`.
pub fn camera_suite<C: Camera + ?Sized>(
    cam: &mut C,
    idle: Duration,
    unplug: &mut dyn FnMut(&mut C),
) -> Result<(), (&'static str, String)> {
    camera_info_is_usable(cam).map_err(|e| ("camera_info_is_usable", e))?;
    controls_read_back_within_range(cam).map_err(|e| ("controls_read_back_within_range", e))?;
    frames_arrive_in_order_and_fill_the_buffer(cam, 5)
        .map_err(|e| ("frames_arrive_in_order_and_fill_the_buffer", e))?;
    stale_frames_are_reported_and_left_unwritten(cam, idle)
        .map_err(|e| ("stale_frames_are_reported_and_left_unwritten", e))?;
    a_wrong_buffer_is_an_error(cam).map_err(|e| ("a_wrong_buffer_is_an_error", e))?;
    reopen_after_disconnect(cam, unplug).map_err(|e| ("reopen_after_disconnect", e))?;
    Ok(())
}

/// `n` depth frames match the sensor's intrinsics, move forward in time, and hold metres
/// (finite, ≥ 0, 0 invalid) with some valid pixels, none beyond `max_range_m`.
///
/// # Errors
/// What broke the contract.
pub fn depth_frames_match_their_info<S: DepthSensor + ?Sized>(
    sensor: &mut S,
    n: usize,
    max_range_m: f32,
) -> Check {
    let info = sensor.info();
    let k = info.intrinsics;
    if !k.is_usable() || k.width == 0 || k.height == 0 {
        return Err(format!("info() reports intrinsics {k:?}"));
    }
    if let Some(p) = info.webcam_from_kinect {
        if p.orthonormality_error() > 1e-6 {
            return Err(format!(
                "info() reports a pose whose rotation is not one: {p:?}"
            ));
        }
    }
    let mut last = None;
    for i in 0..n {
        let f = sensor
            .next_frame()
            .map_err(|e| format!("depth frame {i} failed: {e}"))?;
        if (f.width, f.height) != (k.width, k.height)
            || f.depth_m.len() != (k.width * k.height) as usize
        {
            return Err(format!(
                "depth frame {i} is {}×{} with {} values; the intrinsics describe {}×{}",
                f.width,
                f.height,
                f.depth_m.len(),
                k.width,
                k.height
            ));
        }
        if last.is_some_and(|t| f.timestamp_nanos <= t) {
            return Err(format!("depth frame {i} does not move forward in time"));
        }
        last = Some(f.timestamp_nanos);
        if let Some(bad) = f
            .depth_m
            .iter()
            .find(|&&d| !d.is_finite() || d < 0.0 || d > max_range_m)
        {
            return Err(format!(
                "depth frame {i} holds {bad}, not metres in [0, {max_range_m}] (0 = invalid)"
            ));
        }
        if f.depth_m.iter().all(|&d| d == 0.0) {
            return Err(format!("depth frame {i} has no valid pixel"));
        }
    }
    Ok(())
}

/// Frame sequence numbers move forward (gaps allowed, they are counted drops) and no call
/// takes more than `max_call` (a sensor that delivers nothing must return, not hang).
///
/// # Errors
/// What broke the contract.
pub fn depth_sequence_moves_forward_and_calls_return<S: DepthSensor + ?Sized>(
    sensor: &mut S,
    n: usize,
    max_call: Duration,
) -> Check {
    let mut last: Option<u32> = None;
    for i in 0..n {
        let t = std::time::Instant::now();
        let f = sensor
            .next_frame()
            .map_err(|e| format!("depth frame {i} failed: {e}"))?;
        if t.elapsed() > max_call {
            return Err(format!(
                "next_frame took {:?}, more than {max_call:?}",
                t.elapsed()
            ));
        }
        if let Some(l) = last {
            let step = f.device_sequence.wrapping_sub(l);
            if step == 0 || step > 1 << 20 {
                return Err(format!(
                    "depth frame {i} has sequence {} after {l}",
                    f.device_sequence
                ));
            }
        }
        last = Some(f.device_sequence);
    }
    Ok(())
}

/// After `unplug`, `next_frame` reports `DepthSensorError::Disconnected` within 16 calls,
/// each returning within `max_call`; `reopen` succeeds within 50 tries (only `Disconnected`
/// before), and frames flow again.
///
/// # Errors
/// What broke the contract.
pub fn depth_reopen_after_disconnect<S: DepthSensor + ?Sized>(
    sensor: &mut S,
    unplug: &mut dyn FnMut(&mut S),
    max_call: Duration,
) -> Check {
    use focusd_core::device::DepthSensorError;
    unplug(sensor);
    let mut disconnected = false;
    for _ in 0..16 {
        let t = std::time::Instant::now();
        let r = sensor.next_frame();
        if t.elapsed() > max_call {
            return Err(format!(
                "next_frame of an unplugged sensor took {:?}, more than {max_call:?}",
                t.elapsed()
            ));
        }
        if let Err(DepthSensorError::Disconnected(_)) = r {
            disconnected = true;
            break;
        }
    }
    if !disconnected {
        return Err("no Disconnected error within 16 frames of the unplug".into());
    }
    reopen_within_50_tries(
        || sensor.reopen(),
        |e| matches!(e, DepthSensorError::Disconnected(_)),
        Duration::from_millis(20),
    )?;
    depth_sequence_moves_forward_and_calls_return(sensor, 3, max_call)
        .map_err(|e| format!("after the reopen: {e}"))
}

/// Every check of a depth sensor, in order; the first failure is returned with its name.
///
/// # Errors
/// `(check name, what broke)`.
pub fn depth_suite<S: DepthSensor + ?Sized>(
    sensor: &mut S,
    max_range_m: f32,
    unplug: &mut dyn FnMut(&mut S),
) -> Result<(), (&'static str, String)> {
    let max_call = Duration::from_secs(2);
    depth_frames_match_their_info(sensor, 3, max_range_m)
        .map_err(|e| ("depth_frames_match_their_info", e))?;
    depth_sequence_moves_forward_and_calls_return(sensor, 5, max_call)
        .map_err(|e| ("depth_sequence_moves_forward_and_calls_return", e))?;
    depth_reopen_after_disconnect(sensor, unplug, max_call)
        .map_err(|e| ("depth_reopen_after_disconnect", e))?;
    Ok(())
}
