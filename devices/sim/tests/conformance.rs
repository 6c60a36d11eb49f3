//! The simulator passes the device conformance suite every `Camera` and `DepthSensor` must.

use std::time::Duration;

use focusd_core::config::LensPreset;
use focusd_sim::{SimCamera, SimKinect, SimRig};
use focusd_test_support::conformance;

fn rig(realtime: bool) -> SimRig {
    SimRig {
        width: 160,
        height: 120,
        preset: LensPreset::Dslr,
        // In real time the sensor keeps exposing while nobody reads, as a webcam does: the
        // stale-frame check needs that.
        realtime,
        ..SimRig::default()
    }
}

#[test]
fn the_simulated_webcam_keeps_the_camera_contract() {
    let mut cam = SimCamera::new(&rig(true)).expect("simulated webcam");
    conformance::camera_suite(
        &mut cam,
        Duration::from_millis(250),
        &mut |c: &mut SimCamera| {
            c.unplug(3);
        },
    )
    .unwrap_or_else(|(check, why)| panic!("{check}: {why}"));
}

#[test]
fn the_simulated_kinect_keeps_the_depth_sensor_contract() {
    let mut kinect = SimKinect::new(&rig(false)).expect("simulated Kinect");
    conformance::depth_suite(&mut kinect, 4.5, &mut |k: &mut SimKinect| k.unplug(3))
        .unwrap_or_else(|(check, why)| panic!("{check}: {why}"));
}
