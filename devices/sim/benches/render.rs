//! Render benchmark of the simulated webcam: uncached slice, cached frame, 52-slice stack,
//! the per-frame compositing of a scenario's moving box, and of a moving camera's whole view.
//!
//! Single-threaded (the simulator must run the daemon in real time on one core). Prints a
//! table; the memcpy row is the same-run baseline of this machine's memory speed.

use std::hint::black_box;
use std::time::Instant;

use focusd_core::config::LensPreset;
use focusd_core::device::Camera;
use focusd_sim::{Scenario, SceneKind, SimCamera, SimRig};

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn main() {
    let width = 640u32;
    let height = 480u32;
    println!("focusd-sim render benchmark, {width}x{height}, one thread");
    println!(
        "{:<6} {:>7} {:>10} {:>12} {:>12} {:>12} {:>12} {:>11} {:>10}",
        "preset",
        "layers",
        "build ms",
        "slice ms",
        "slice max",
        "stack52 s",
        "frame ms",
        "blend ms",
        "frames/s"
    );
    let frame_len = (width * height * 3) as usize;
    let src = vec![7u8; frame_len];
    let mut dst = vec![0u8; frame_len];
    let t = Instant::now();
    let reps = 200;
    for _ in 0..reps {
        dst.copy_from_slice(black_box(&src));
        black_box(&mut dst);
    }
    let memcpy_ms = ms(t) / f64::from(reps);
    for preset in [LensPreset::C920, LensPreset::Dslr] {
        let cfg = SimRig {
            seed: 7,
            width,
            height,
            preset,
            realtime: false,
            settle_frames: 2,
            ..SimRig::default()
        };
        let t = Instant::now();
        let mut cam = SimCamera::new(&cfg).expect("bench config is valid");
        let build_ms = ms(t);
        let range = cam.info().sweep_control;
        // 52-slice stack at evenly spaced (fractional) controls, each rendered uncached.
        let n = 52;
        let t = Instant::now();
        let mut worst: f64 = 0.0;
        for i in 0..n {
            let c = f64::from(range.min)
                + f64::from(range.max - range.min) * f64::from(i) / f64::from(n - 1);
            let ts = Instant::now();
            black_box(cam.render_noise_free(c));
            worst = worst.max(ms(ts));
        }
        let stack_s = ms(t) / 1e3;
        let slice_ms = stack_s * 1e3 / f64::from(n);
        // Cached frames: warm the cache, then time steady-state frames (noise + quantise).
        cam.prewarm();
        let mut buf = vec![0u8; frame_len];
        cam.set_sweep_control(range.min)
            .expect("sim accepts controls");
        for _ in 0..5 {
            cam.next_frame(&mut buf).expect("frame");
        }
        let frames = 300;
        let t = Instant::now();
        for _ in 0..frames {
            black_box(cam.next_frame(&mut buf).expect("frame"));
        }
        let frame_ms = ms(t) / f64::from(frames);
        // Unsettled-lens frames: blend of two cached slices plus noise.
        let t = Instant::now();
        let mut blends = 0;
        let mut v = range.min;
        for _ in 0..150 {
            v = if v == range.min {
                range.min + range.step
            } else {
                range.min
            };
            cam.set_sweep_control(v).expect("sim accepts controls");
            black_box(cam.next_frame(&mut buf).expect("frame"));
            blends += 1;
        }
        let blend_ms = ms(t) / f64::from(blends);
        println!(
            "{:<6} {:>7} {:>10.1} {:>12.1} {:>12.1} {:>12.2} {:>12.2} {:>11.2} {:>10.0}",
            preset.name(),
            cam.layer_count(),
            build_ms,
            slice_ms,
            worst,
            stack_s,
            frame_ms,
            blend_ms,
            1e3 / frame_ms
        );
    }
    scenario_frames(width, height);
    driving_frames(width, height);
    println!("baseline: memcpy of one {width}x{height} RGB24 frame: {memcpy_ms:.3} ms");
    println!(
        "slice ms = uncached noise-free render of one focus value (mean over the stack), \
         stack52 s = 52 such slices, frame ms = cached frame (shot+read noise, 8-bit \
         quantisation), blend ms = unsettled-lens frame (blend of two cached slices + noise)"
    );
}

/// Frames of the approaching-box scenario (`scenarios/approach.toml`, `dslr`): the box
/// composited over the cached wall every frame, the focus stepping through 16 positions with
/// one settle frame each (a blend, as the daemon's sweep sees them); ms per frame while the
/// box is far (3 m, about 90 px wide) and near (0.5 m, filling the frame).
fn scenario_frames(width: u32, height: u32) {
    let (scenario, mut cam, controls) = sweeping_camera("approach.toml", width, height);
    let mut buf = vec![0u8; (width * height * 3) as usize];
    let o = &scenario.objects[0];
    let moving_from = o.motion_start_s(7, 0, 0);
    let (mut far, mut near) = ((0.0, 0u32), (0.0, 0u32));
    let mut i = 0usize;
    // One repetition of the scenario: 7.3 s of frames at 30 fps.
    for n in 0..219_u32 {
        if n % 2 == 0 {
            cam.set_sweep_control(controls[i % 16])
                .expect("sim accepts controls");
            i += 1;
        }
        let t = Instant::now();
        black_box(cam.next_frame(&mut buf).expect("frame"));
        let spent = ms(t);
        let z = o.centre_at_m(7, 0, cam.scene_time_s())[2];
        if cam.scene_time_s() < moving_from {
            far = (far.0 + spent, far.1 + 1);
        } else if z <= 0.5 + 1e-9 {
            near = (near.0 + spent, near.1 + 1);
        }
    }
    println!(
        "scenario {:?} (dslr, 16 positions, 1 settle frame): {:.2} ms/frame with the box at \
         3 m, {:.2} ms/frame at 0.5 m",
        scenario.description,
        far.0 / f64::from(far.1.max(1)),
        near.0 / f64::from(near.1.max(1))
    );
}

/// Frames of `scenarios/drive-toward.toml` (`dslr`, the focus stepping as in
/// [`scenario_frames`]): ms per frame while the camera stands (the box composited over the
/// cached wall) and while it drives (the wall composited too, every frame).
fn driving_frames(width: u32, height: u32) {
    let (scenario, mut cam, controls) = sweeping_camera("drive-toward.toml", width, height);
    let mut buf = vec![0u8; (width * height * 3) as usize];
    let (mut still, mut driving) = ((0.0, 0u32), (0.0, 0u32));
    let mut last_z = 0.0;
    // One repetition: 7.3 s of frames at 30 fps.
    for n in 0..219_u32 {
        if n % 2 == 0 {
            cam.set_sweep_control(controls[n as usize / 2 % 16])
                .expect("sim accepts controls");
        }
        let t = Instant::now();
        black_box(cam.next_frame(&mut buf).expect("frame"));
        let spent = ms(t);
        let z = scenario.camera_at_m(cam.scene_time_s())[2];
        if (z - last_z).abs() > 1e-9 {
            driving = (driving.0 + spent, driving.1 + 1);
        } else {
            still = (still.0 + spent, still.1 + 1);
        }
        last_z = z;
    }
    println!(
        "scenario {:?} (dslr, 16 positions, 1 settle frame): {:.2} ms/frame standing, {:.2} \
         ms/frame driving ({} frames)",
        scenario.description,
        still.0 / f64::from(still.1.max(1)),
        driving.0 / f64::from(driving.1.max(1)),
        driving.1
    );
}

/// A `dslr` camera on the shipped scenario `file` (seed 7, one settle frame, not paced), and
/// 16 focus positions over its control range, prewarmed.
fn sweeping_camera(file: &str, width: u32, height: u32) -> (Scenario, SimCamera, Vec<i32>) {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios")
        .join(file);
    let scenario = Scenario::load(&path, 7).expect("the shipped scenario loads");
    let cfg = SimRig {
        width,
        height,
        preset: LensPreset::Dslr,
        realtime: false,
        settle_frames: 1,
        scene: SceneKind::Scenario(scenario.clone()),
        ..SimRig::default()
    };
    let mut cam = SimCamera::new(&cfg).expect("bench config is valid");
    let range = cam.info().sweep_control;
    let controls: Vec<i32> = (0..16)
        .map(|i| {
            cam.set_sweep_control(range.min + (range.max - range.min) * i / 15)
                .expect("sim accepts controls")
        })
        .collect();
    cam.prewarm_values(&controls);
    (scenario, cam, controls)
}
