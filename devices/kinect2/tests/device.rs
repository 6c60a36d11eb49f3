//! The Kinect V2 backend against the real libfreenect2. Without a device it must say so and
//! return at once; with one its frames keep the depth-sensor contract every backend keeps.
//! Without a Kinect the device check is skipped with a message, unless `FOCUSD_REQUIRE_KINECT`
//! is set (then a missing Kinect fails). The suite's unplug check needs hands: pull the cable
//! while `focusd` runs and watch `depth_reconnects` in `focusctl status`.

use std::io::Write as _;
use std::time::{Duration, Instant};

use focusd_core::config::DepthSensorConfig;
use focusd_core::depth_sensor::PacketPipeline;
use focusd_kinect2::{available_pipelines, Kinect2Config, Kinect2Error, Kinect2Sensor};
use focusd_test_support::conformance;

/// The shipped defaults of `[depth-sensor]`.
fn config() -> Kinect2Config {
    Kinect2Config::from(&DepthSensorConfig::default())
}

fn required() -> bool {
    std::env::var_os("FOCUSD_REQUIRE_KINECT").is_some()
}

#[test]
fn opening_reports_what_the_bus_holds_and_never_hangs() {
    assert!(available_pipelines().contains(&PacketPipeline::Cpu));
    let t = Instant::now();
    match Kinect2Sensor::open(config()) {
        Ok(sensor) => assert!(!sensor.serial().is_empty()),
        Err(e @ Kinect2Error::NotFound { .. }) => {
            assert!(!required(), "FOCUSD_REQUIRE_KINECT is set: {e}");
            let msg = e.to_string();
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
fn an_attached_kinect_delivers_frames_as_the_depth_sensor_contract_says() {
    let mut sensor = match Kinect2Sensor::open(config()) {
        Ok(s) => s,
        Err(e @ Kinect2Error::NotFound { .. }) if !required() => {
            // Written to the stderr handle directly: libtest captures `eprintln!`, and a skip
            // must be visible in a plain `cargo test`.
            let _ = writeln!(
                std::io::stderr(),
                "SKIPPED an_attached_kinect_delivers_frames_as_the_depth_sensor_contract_says: \
                 {e}; set FOCUSD_REQUIRE_KINECT=1 to make this a failure"
            );
            return;
        }
        Err(e) => panic!("{e}"),
    };
    conformance::depth_frames_match_their_info(&mut sensor, 30, 4.5)
        .unwrap_or_else(|why| panic!("{why}"));
    conformance::depth_sequence_moves_forward_and_calls_return(
        &mut sensor,
        30,
        Duration::from_secs(2),
    )
    .unwrap_or_else(|why| panic!("{why}"));
}
