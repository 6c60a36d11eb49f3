//! Per-stack work of `focus-register` — dense registration, cleaning, the slices' resize and
//! the valid-only downsampling, exactly the library calls the consumer makes — on a 640×480
//! stack of 10 slices and a Kinect frame from the simulator, against a numpy/OpenCV
//! implementation of the same steps (`benches/sample_reference.py`) run in the same process
//! tree on the same inputs.
//!
//! Run: `FOCUSD_BENCH_PYTHON=<python with numpy + opencv-python-headless> cargo bench -p
//! focus-register --bench sample` (without the variable the reference column is skipped).
#![forbid(unsafe_code)]

use std::process::Command;
use std::time::Instant;

use focusd_core::config::{LensPreset, RegisterConfig};
use focusd_core::device::{Camera, DepthSensor};
use focusd_core::geometry::Registration;
use focusd_core::sample::{fill_sample, registered_depth, Crop, SampleOut, SampleShape};
use focusd_sim::{SimCamera, SimKinect, SimRig};

const SLICES: i32 = 10;

fn median_min(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    (v[v.len() / 2], v[0])
}

fn json_number(text: &str, key: &str) -> Option<f64> {
    let pat = format!("\"{key}\":");
    let start = text.find(&pat)? + pat.len();
    let rest = text[start..].trim_start();
    let end = rest
        .find(|c: char| !(c.is_ascii_digit() || "+-.eE".contains(c)))
        .unwrap_or(rest.len());
    rest[..end].parse().ok()
}

#[expect(clippy::too_many_lines, reason = "inputs, one timing loop, one table")]
fn main() {
    let rig = SimRig {
        preset: LensPreset::Dslr,
        realtime: false,
        ..SimRig::default()
    };
    let mut cam = SimCamera::new(&rig).expect("simulated webcam");
    let mut kinect = SimKinect::new(&rig).expect("simulated Kinect");
    let (w, h) = (rig.width, rig.height);
    let frame_len = w as usize * h as usize * 3;
    let mut slices = vec![0u8; frame_len * SLICES as usize];
    for (i, out) in slices.chunks_exact_mut(frame_len).enumerate() {
        let control = i32::try_from(i).unwrap_or(0) * 250 / (SLICES - 1);
        cam.set_sweep_control(control).expect("focus");
        // The settle frames the simulated lens needs, then the slice.
        for _ in 0..=rig.settle_frames {
            while cam.next_frame(out).expect("frame").stale {}
        }
    }
    let depth = kinect.next_frame().expect("depth frame").depth_m;
    let (webcam, info) = (cam.intrinsics(), kinect.info());
    let pose = info
        .webcam_from_kinect
        .expect("the simulator knows its pose");
    let r = RegisterConfig::default();
    let params = r.clean_params();
    let crop = Crop::centred(w, h, r.input_width, r.input_height);
    let shape = SampleShape {
        input_width: r.input_width,
        input_height: r.input_height,
        output_width: r.output_width,
        output_height: r.output_height,
    };
    let n_in = r.input_width as usize * r.input_height as usize * 3 * SLICES as usize;
    let n_out = r.output_width as usize * r.output_height as usize;
    let (mut s_out, mut d_out, mut m_out, mut sup) = (
        vec![0u8; n_in],
        vec![0.0f32; n_out],
        vec![0u8; n_out],
        vec![0u16; n_out],
    );
    let mut registered = vec![0.0f32; w as usize * h as usize];
    let mut registration = Registration::new();
    let mut once = |registration: &mut Registration| {
        registered_depth(
            registration,
            (&depth, &info.intrinsics),
            &pose,
            &webcam,
            &params,
            &mut registered,
        )
        .expect("registration");
        fill_sample(
            slices.chunks_exact(frame_len),
            w,
            &registered,
            (crop, shape),
            &params,
            SampleOut {
                slices: &mut s_out,
                depth_m: &mut d_out,
                mask: &mut m_out,
                support: &mut sup,
                full_depth_m: None,
            },
        )
    };
    let valid = once(&mut registration);
    let reps = 20;
    let mut times = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t0 = Instant::now();
        once(&mut registration);
        times.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    let (rust_ms, rust_min) = median_min(times);
    let python = std::env::var("FOCUSD_BENCH_PYTHON").ok();
    println!(
        "focus-register per stack: {w}x{h}, {SLICES} slices → {}x{} input, {}x{} output; \
         reference: {}",
        r.input_width,
        r.input_height,
        r.output_width,
        r.output_height,
        python
            .as_deref()
            .unwrap_or("skipped (set FOCUSD_BENCH_PYTHON)")
    );
    println!("| rust ms (median / min) | numpy/OpenCV ms (median / min) | ratio (median) | outputs valid | agree |");
    println!("|---:|---:|---:|---:|---:|");
    let Some(py) = python else {
        println!("| {rust_ms:.1} / {rust_min:.1} | – | – | {valid}/{n_out} | – |");
        return;
    };
    let dir = std::env::temp_dir().join(format!("focus-register-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    std::fs::write(dir.join("slices.u8"), &slices).expect("write slices");
    let bytes: Vec<u8> = depth.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(dir.join("kinect.f32"), bytes).expect("write depth");
    let k = |k: &focusd_core::geometry::Intrinsics| {
        format!(
            "{{\"width\": {}, \"height\": {}, \"fx\": {}, \"fy\": {}, \"cx\": {}, \"cy\": {}, \
             \"distortion\": {:?}}}",
            k.width, k.height, k.fx, k.fy, k.cx, k.cy, k.distortion
        )
    };
    let json = format!(
        "{{\"width\": {w}, \"height\": {h}, \"slices\": {SLICES}, \"sensor\": {}, \"webcam\": {}, \
         \"rotation\": {:?}, \"translation_m\": {:?}, \"crop\": [{}, {}, {}, {}], \"shape\": \
         [{}, {}, {}, {}], \"edge_rel\": {}, \"open_radius_px\": {}, \"blur_sigma_px\": {}, \
         \"min_support\": {}}}",
        k(&info.intrinsics),
        k(&webcam),
        pose.rotation,
        pose.translation_m,
        crop.x0,
        crop.y0,
        crop.width,
        crop.height,
        r.input_width,
        r.input_height,
        r.output_width,
        r.output_height,
        params.edge_rel,
        params.open_radius_px,
        params.blur_sigma_px,
        params.min_support
    );
    std::fs::write(dir.join("params.json"), json).expect("write params");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/sample_reference.py");
    let out = Command::new(&py)
        .arg(script)
        .arg(&dir)
        .arg("7")
        .output()
        .expect("run the reference");
    assert!(
        out.status.success(),
        "reference failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let (py_ms, py_min) = (
        json_number(&text, "median_ms").expect("median_ms"),
        json_number(&text, "min_ms").expect("min_ms"),
    );
    let theirs: Vec<f32> = std::fs::read(dir.join("depth.f32"))
        .expect("reference depth")
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    // Agreement: same validity, and within 0.5 % where both are valid.
    let agree = d_out
        .iter()
        .zip(&theirs)
        .filter(|(a, b)| match (**a > 0.0, **b > 0.0) {
            (true, true) => (*a - *b).abs() <= 0.005 * **b,
            (false, false) => true,
            _ => false,
        })
        .count();
    println!(
        "| {rust_ms:.1} / {rust_min:.1} | {py_ms:.1} / {py_min:.1} | {:.2} | {valid}/{n_out} | \
         {agree}/{n_out} |",
        rust_ms / py_ms
    );
    let _ = std::fs::remove_dir_all(&dir);
}
