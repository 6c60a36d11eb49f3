//! The incremental update of a rolling stack against a full recompute, on 640×480 stacks of
//! 16 slices, in the same run.
//!
//! A rolling stack brings one new slice per frame; `DepthFromFocus::compute_changed` measures
//! only that slice and updates the per-pixel peak state, `DepthFromFocus::compute` measures
//! all 16. Goal: the update costs at most 2/16 of the full recompute. Each slice of a second
//! scene replaces the first scene's in turn, so the peak moves under many pixels (the
//! update's worst case: those pixels' curves are scanned again).
//!
//! Run: `cargo bench -p focusd-dff --bench rolling`.
#![forbid(unsafe_code)]
#![expect(
    clippy::many_single_char_names,
    clippy::cast_possible_truncation,
    clippy::cast_precision_loss,
    reason = "image code reads best with w, h, d, c; 640x480 sizes cast freely"
)]

use std::time::Instant;

use focusd_dff::synthetic::{lens, render_stack, texture};
use focusd_dff::{DepthFromFocus, DffParams, FocalStack};

const W: usize = 640;
const H: usize = 480;
const N: usize = 16;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let lens = lens(100);
    let controls: Vec<i32> = (0..N)
        .map(|i| i32::try_from(i * 100 / (N - 1)).unwrap_or(0))
        .collect();
    let tex = texture(W, H, 9);
    let scene = |split: usize, near: f32| -> Vec<f32> {
        (0..W * H)
            .map(|i| if i % W < split { near } else { 1.6 })
            .collect()
    };
    let a = render_stack(&tex, W, H, &scene(W / 2, 0.5), &lens, &controls, 1.0, 1);
    let same = render_stack(&tex, W, H, &scene(W / 2, 0.5), &lens, &controls, 1.0, 2);
    let moved = render_stack(&tex, W, H, &scene(W / 3, 0.8), &lens, &controls, 1.0, 3);
    let frame = W * H * 3;
    println!(
        "| threads | scene | full recompute ms (median) | one new slice ms (median) | ratio | goal |"
    );
    println!("|---|---|---|---|---|---|");
    for threads in [1, 2] {
        for (what, b) in [
            ("still (fresh noise)", &same),
            ("changing (peaks move)", &moved),
        ] {
            let params = DffParams {
                threads,
                ..DffParams::default()
            };
            let mut dff = DepthFromFocus::new(W as u32, H as u32, params).expect("config");
            let (mut d, mut c) = (vec![0.0; W * H], vec![0.0; W * H]);
            let view = FocalStack::packed(&a, W as u32, H as u32, &controls).expect("view");
            let mut full = Vec::new();
            for _ in 0..12 {
                let t = Instant::now();
                dff.compute(&view, &lens, &mut d, &mut c).expect("compute");
                full.push(t.elapsed().as_secs_f64() * 1e3);
            }
            dff.compute_changed(&view, &lens, &[true; N], &mut d, &mut c)
                .expect("compute");
            let mut rolling = a.clone();
            let mut one = Vec::new();
            for k in 0..3 * N {
                let s = k % N;
                let src = if (k / N).is_multiple_of(2) { b } else { &a };
                rolling[s * frame..(s + 1) * frame]
                    .copy_from_slice(&src[s * frame..(s + 1) * frame]);
                let mut changed = [false; N];
                changed[s] = true;
                let view =
                    FocalStack::packed(&rolling, W as u32, H as u32, &controls).expect("view");
                let t = Instant::now();
                dff.compute_changed(&view, &lens, &changed, &mut d, &mut c)
                    .expect("compute");
                one.push(t.elapsed().as_secs_f64() * 1e3);
            }
            let (f, o) = (median(full), median(one));
            println!(
                "| {threads} | {what} | {f:.2} | {o:.2} | {:.3} | ≤ {:.3} |",
                o / f,
                2.0 / N as f64
            );
        }
    }
}
