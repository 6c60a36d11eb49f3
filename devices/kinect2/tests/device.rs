//! The Kinect V2 backend against the real libfreenect2: without a device it says so and
//! returns at once; with one (`cargo test -p focusd-kinect2 -- --ignored`) its frames keep the
//! depth-sensor contract (the unplug check of the suite needs hands: pull the cable while
//! `focusd` runs and watch `depth_reconnects` in `focusctl status`).

use std::time::{Duration, Instant};

use focusd_core::config::DepthSensorConfig;
use focusd_core::depth_sensor::PacketPipeline;
use focusd_kinect2::{available_pipelines, Kinect2Config, Kinect2Error, Kinect2Sensor};

/// The shipped defaults of `[depth-sensor]`.
fn config() -> Kinect2Config {
    Kinect2Config::from(&DepthSensorConfig::default())
}

#[test]
fn opening_reports_what_the_bus_holds_and_never_hangs() {
    assert!(available_pipelines().contains(&PacketPipeline::Cpu));
    let t = Instant::now();
    match Kinect2Sensor::open(config()) {
        // A machine with a Kinect attached.
        Ok(sensor) => assert!(!sensor.serial().is_empty()),
        Err(Kinect2Error::NotFound { count }) => {
            assert_eq!(count, 0);
            let msg = Kinect2Error::NotFound { count }.to_string();
            assert!(msg.starts_with("no Kinect V2 found (0 devices)"), "{msg}");
        }
        Err(e) => panic!("unexpected: {e}"),
    }
    assert!(t.elapsed() < Duration::from_secs(20), "{:?}", t.elapsed());
    // A serial that is not there is named, whatever is attached.
    let wrong = Kinect2Config {
        serial: Some("000000000000-not-a-kinect".into()),
        ..config()
    };
    match Kinect2Sensor::open(wrong) {
        Err(Kinect2Error::NotFound { .. }) => {}
        Err(Kinect2Error::SerialNotFound { serial, .. }) => {
            assert_eq!(serial, "000000000000-not-a-kinect");
        }
        other => panic!("unexpected: {other:?}"),
    }
}

#[test]
#[ignore = "needs a Kinect V2 attached"]
fn an_attached_kinect_delivers_frames_as_the_depth_sensor_contract_says() {
    use focusd_test_support::conformance;
    let mut sensor = Kinect2Sensor::open(config()).unwrap();
    conformance::depth_frames_match_their_info(&mut sensor, 30, 4.5).unwrap();
    conformance::depth_sequence_moves_forward_and_calls_return(
        &mut sensor,
        30,
        Duration::from_secs(2),
    )
    .unwrap();
}
