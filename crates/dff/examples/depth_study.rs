//! The sweep plan and the noise, measured: depth from focus on the simulator's procedural
//! scenes against their exact ground truth, with the consumer's default settings
//! ([`DffParams::from_config`] of a default `[dff]`).
//!
//! 1. **Plan**: at N = 16, the even-in-control plan against the depth-of-field plan of a
//!    default `[sweep]` (0.3–5 m), and for `dslr` the even plan at N = 51; `AbsRel`, δ < 1.25,
//!    RMSE and coverage over every pixel, and the pixels whose true depth lies beyond the
//!    sweep's farthest finite slice: how many got a finite depth, how many of those were more
//!    than 25 % wrong, how many were marked "farther than".
//! 2. **Noise**: the simulator's default noisy sensor against the same scene noise-free, at
//!    the default plan and N = 16, with the noise estimate on and off (the default: a fixed
//!    noise floor, the raw confidence).
//!
//! Every plan is also run with `dff.interpolation = "reciprocal"` (the rows so marked). The
//! last plan row of each scene fixes the modified Laplacian's tap at 2 pixels: the consumer's
//! behaviour before `dff.step-from-sweep`.
//!
//! `cargo run --release -p focusd-dff --example depth_study [FIRST_SEED] [SEEDS]`
//! (default seeds 10, 11, 12: not the ones the defaults were chosen on).
#![forbid(unsafe_code)]
#![expect(
    clippy::many_single_char_names,
    clippy::cast_precision_loss,
    reason = "the textbook w, h, n, d, c, t of an image and its depth; pixel counts"
)]

use focusd_core::config::{DffConfig, LensPreset, SweepConfig, SweepPlanKind};
use focusd_core::depthmap::{score, Score, FARTHER_THAN_BOUND};
use focusd_core::device::Camera;
use focusd_core::optics::LensModel;
use focusd_dff::{DepthFromFocus, DffParams, DffStats, FocalStack, PeakInterpolation};
use focusd_sim::{SimCamera, SimRig};

struct Run {
    score: Score,
    /// Pixels truly beyond the farthest finite slice.
    beyond: u64,
    /// Of those: given a finite depth, of which more than 25 % wrong; marked farther.
    beyond_finite: u64,
    beyond_wrong: u64,
    beyond_marked: u64,
    noise_sigma: Option<f32>,
    stats: DffStats,
}

fn run(
    cam: &mut SimCamera,
    lens: &LensModel,
    controls: &[i32],
    truth: &[f32],
    params: DffParams,
) -> Run {
    let info = cam.info();
    let (w, h) = (info.width, info.height);
    let pixels = cam.expose_stack(controls);
    let view = FocalStack::packed(&pixels, w, h, controls).expect("stack");
    let n = w as usize * h as usize;
    let (mut d, mut c) = (vec![0.0; n], vec![0.0; n]);
    let mut dff = DepthFromFocus::new(w, h, params).expect("dff");
    let stats = dff.compute(&view, lens, &mut d, &mut c).expect("dff");
    // Farthest finite slice: the largest finite in-focus distance of the sweep.
    let far_finite = controls
        .iter()
        .map(|&k| lens.in_focus_distance_m(f64::from(k)))
        .filter(|m| m.is_finite())
        .fold(0.0_f64, f64::max);
    let (mut beyond, mut finite, mut wrong, mut marked) = (0, 0, 0, 0);
    for i in 0..n {
        let t = f64::from(truth[i]);
        if !(t.is_finite() && t > far_finite) {
            continue;
        }
        beyond += 1;
        if d[i] > 0.0 && d[i].is_finite() {
            finite += 1;
            if (f64::from(d[i]) - t).abs() / t > 0.25 {
                wrong += 1;
            }
        }
        if c[i] == FARTHER_THAN_BOUND {
            marked += 1;
        }
    }
    Run {
        score: score(&d, None, 0.0, truth),
        beyond,
        beyond_finite: finite,
        beyond_wrong: wrong,
        beyond_marked: marked,
        noise_sigma: dff.noise_sigma(),
        stats,
    }
}

fn camera(preset: LensPreset, seed: u64, noisy: bool) -> SimCamera {
    let mut cfg = SimRig {
        seed,
        preset,
        realtime: false,
        ..SimRig::default()
    };
    if !noisy {
        cfg.read_noise = 0.0;
        cfg.shot_noise = false;
    }
    SimCamera::new(&cfg).expect("simulator config")
}

fn plan(cam: &SimCamera, kind: SweepPlanKind, slices: usize) -> Vec<i32> {
    let info = cam.info();
    let sweep = SweepConfig {
        slices,
        plan: kind,
        ..SweepConfig::default()
    };
    sweep
        .plan(info.sweep_control, info.lens.as_ref())
        .expect("plan")
        .controls
}

fn row(label: &str, r: &Run) {
    let s = &r.score;
    println!(
        "| {label} | {:.4} | {:.3} | {:.3} | {:.1} % | {} | {} | {} | {} |",
        s.abs_rel,
        s.delta_1_25,
        s.rmse_m,
        100.0 * s.coverage,
        r.beyond,
        r.beyond_finite,
        r.beyond_wrong,
        r.beyond_marked
    );
}

/// One scene's noise comparison: per setting, the noisy run and the noise-free one.
type NoiseRows = (LensPreset, u64, Vec<(&'static str, Run, Run)>);

fn main() {
    let mut args = std::env::args().skip(1).map(|a| a.parse::<u64>().ok());
    let first = args.next().flatten().unwrap_or(10);
    let count = args.next().flatten().unwrap_or(3);
    let defaults = DffParams::from_config(&DffConfig::default());
    let reciprocal = DffParams {
        interpolation: PeakInterpolation::Reciprocal,
        ..defaults.clone()
    };
    let fixed_step = DffParams {
        step_from_sweep: false,
        ..defaults.clone()
    };
    println!(
        "depth_study: focusd-sim planes scenes, 640x480, seeds {first}..{}; default [dff] \
         (noise estimate off unless said)",
        first + count - 1
    );
    println!();
    println!("## Plan (default noisy sensor)");
    println!();
    println!(
        "| preset · seed · plan | AbsRel | δ<1.25 | RMSE m | coverage | beyond farthest finite \
         slice | of them finite | finite & >25 % off | marked farther |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|");
    let mut noise_rows: Vec<NoiseRows> = Vec::new();
    for preset in [LensPreset::Dslr, LensPreset::C920] {
        for seed in first..first + count {
            let mut cam = camera(preset, seed, true);
            let lens = cam.info().lens.expect("sim lens");
            let truth = cam.ground_truth_depth_m().expect("truth").to_vec();
            let mut plans = vec![
                (
                    "even-control 16",
                    plan(&cam, SweepPlanKind::EvenControl, 16),
                ),
                (
                    "depth-of-field 16",
                    plan(&cam, SweepPlanKind::DepthOfField, 16),
                ),
            ];
            if preset == LensPreset::Dslr {
                plans.push((
                    "even-control 51",
                    plan(&cam, SweepPlanKind::EvenControl, 51),
                ));
            }
            for (name, controls) in &plans {
                let r = run(&mut cam, &lens, controls, &truth, defaults.clone());
                row(&format!("{} · {seed} · {name}", preset.name()), &r);
                let r = run(&mut cam, &lens, controls, &truth, reciprocal.clone());
                row(
                    &format!("{} · {seed} · {name}, reciprocal", preset.name()),
                    &r,
                );
            }
            // The same even plan with the tap distance fixed at 2 (before step-from-sweep).
            let r = run(&mut cam, &lens, &plans[0].1, &truth, fixed_step.clone());
            row(
                &format!("{} · {seed} · even-control 16, step-px 2", preset.name()),
                &r,
            );
            // Noise: the default plan, noisy vs clean, estimate on and off.
            let controls = plan(&cam, SweepConfig::default().plan, 16);
            let (fixed, estimated) = (
                DffParams {
                    estimate_noise: false,
                    ..defaults.clone()
                },
                DffParams {
                    estimate_noise: true,
                    ..defaults.clone()
                },
            );
            let recip_fixed = DffParams {
                interpolation: PeakInterpolation::Reciprocal,
                ..fixed.clone()
            };
            let mut clean = camera(preset, seed, false);
            let mut pairs = Vec::new();
            for (label, params) in [
                ("on", estimated),
                ("off (fixed floor)", fixed),
                ("off, reciprocal", recip_fixed),
            ] {
                let noisy = run(&mut cam, &lens, &controls, &truth, params.clone());
                let clean = run(&mut clean, &lens, &controls, &truth, params);
                pairs.push((label, noisy, clean));
            }
            noise_rows.push((preset, seed, pairs));
        }
    }
    print_noise(&noise_rows);
}

/// The noise table: each setting on the noisy sensor against the same scene noise-free.
fn print_noise(noise_rows: &[NoiseRows]) {
    println!();
    println!("## Noise (the default plan, N = 16)");
    println!();
    println!(
        "| preset · seed | estimate | σ̂ noisy (luma DN) | coverage noisy / clean | AbsRel noisy / \
         clean | AbsRel ratio | noisy: below floor / low confidence / edge / farther |"
    );
    println!("|---|---|---:|---:|---:|---:|---:|");
    for (preset, seed, pairs) in noise_rows {
        for (label, n, c) in pairs {
            let pct = |v: u64| 100.0 * v as f64 / n.stats.pixels.max(1) as f64;
            println!(
                "| {} · {seed} | {label} | {} | {:.1} % / {:.1} % | {:.4} / {:.4} | {:.2} | \
                 {:.1} / {:.1} / {:.1} / {:.1} % |",
                preset.name(),
                n.noise_sigma.map_or("–".to_owned(), |s| format!("{s:.2}")),
                100.0 * n.score.coverage,
                100.0 * c.score.coverage,
                n.score.abs_rel,
                c.score.abs_rel,
                n.score.abs_rel / c.score.abs_rel,
                pct(n.stats.below_noise_floor),
                pct(n.stats.low_confidence),
                pct(n.stats.edge_peaks),
                pct(n.stats.farther),
            );
        }
    }
}
