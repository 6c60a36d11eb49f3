//! Time per stack against the number of slices and threads (min of repetitions), to separate
//! the per-slice cost from the per-stack cost: `cargo run --release -p focus-dff --example scaling`.
#![forbid(unsafe_code)]

use std::time::Instant;

use focusd_dff::{DepthFromFocus, DffParams, FocalStack, FocusMeasure};

fn main() {
    let (w, h) = (640_usize, 480_usize);
    let lens = focusd_dff::synthetic::lens(250);
    let mut noise = focusd_dff::synthetic::Noise::new(5);
    #[expect(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        reason = "bytes"
    )]
    let pixels: Vec<u8> = (0..52 * w * h * 3)
        .map(|_| (noise.uniform() * 255.0) as u8)
        .collect();
    println!("| threads | slices | measure | min ms | ms per slice |");
    println!("|---:|---:|---|---:|---:|");
    for threads in [1, 2] {
        for slices in [3_i32, 10, 52] {
            let controls: Vec<i32> = (0..slices).map(|i| i * 250 / (slices - 1)).collect();
            #[expect(clippy::cast_possible_truncation, reason = "small sizes")]
            let view = FocalStack::packed(&pixels, w as u32, h as u32, &controls).expect("view");
            for measure in [
                FocusMeasure::ModifiedLaplacian,
                FocusMeasure::GreyLevelVariance,
            ] {
                let cfg = DffParams {
                    threads,
                    ..DffParams::for_measure(measure)
                };
                #[expect(clippy::cast_possible_truncation, reason = "small sizes")]
                let mut dff = DepthFromFocus::new(w as u32, h as u32, cfg).expect("config");
                let (mut d, mut c) = (vec![0.0; w * h], vec![0.0; w * h]);
                let mut best = f64::INFINITY;
                for _ in 0..12 {
                    let t0 = Instant::now();
                    dff.compute(&view, &lens, &mut d, &mut c).expect("dff");
                    best = best.min(t0.elapsed().as_secs_f64() * 1e3);
                }
                println!(
                    "| {threads} | {slices} | {} | {best:.2} | {:.3} |",
                    measure.pertuz_name(),
                    best / f64::from(slices)
                );
            }
        }
    }
}
