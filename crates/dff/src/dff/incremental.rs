//! Depth from focus updated slice by slice, for rolling stacks.
//!
//! A rolling stack differs from the one before it in one slice (the position captured last);
//! recomputing every slice's focus measure for it repeats `N − 1` measures whose input has not
//! changed. [`DepthFromFocus::compute_changed`] keeps every slice's measure (one `f32` plane
//! per slice) and measures only the slices it is told changed; the running state the peak fit
//! needs is then updated per pixel in constant time: the new value either beats the best,
//! leaves it alone, or — where it lowered the best slice's own value — the pixel's curve is
//! scanned again. Sums are carried along and recomputed exactly whenever slice 0 changes, so
//! their rounding never accumulates over more than one sweep. The result is the one
//! [`DepthFromFocus::compute`] gives for the same stack: exactly after a full measure or a
//! change of slice 0, otherwise up to the sums' rounding.

use pulp::WithSimd;
use rayon::prelude::*;

use super::{
    BufferSink, DepthFromFocus, DffError, DffStats, Finish, FinishPass, FocalStack, PeakMap,
    SliceInputs, Strip, Summary, STRIP_ROWS,
};
use focusd_core::format::SliceFormat;
use focusd_core::optics::LensModel;

/// Every slice's measure rows of one strip, the rows of a slice being replaced, and every
/// pixel's peak mapping.
#[derive(Debug, Default)]
pub(super) struct StripPlanes {
    /// `slices × rows × width`.
    planes: Vec<f32>,
    incoming: Vec<f32>,
    /// Per pixel: the best slice its mapping is for, and that mapping ([`PeakMap`]).
    mapped_idx: Vec<u32>,
    mapped_control: Vec<f32>,
    mapped_inverse_m: Vec<f32>,
    /// Pixels whose curve is to be scanned again.
    rescans: Vec<usize>,
}

/// What the kept planes were measured with; any change measures every slice afresh.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct PlanesKey {
    controls: Vec<i32>,
    lens: LensModel,
    format: SliceFormat,
    row_stride_bytes: usize,
    step: usize,
    alignment: Option<Vec<f32>>,
}

/// How one [`DepthFromFocus::compute_changed`] went.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ChangedStats {
    /// Slices whose focus measure was computed (all of them on the first stack, after a
    /// change of sweep, geometry or alignment, and with the noise estimate on).
    pub measured: usize,
    /// Pixels whose focus curve had to be scanned again (their best slice's value fell).
    pub rescanned: u64,
}

impl DepthFromFocus {
    /// Like [`DepthFromFocus::compute`], measuring only the slices `changed` marks (one flag
    /// per slice) and reusing the others' measures from the previous call. Everything is
    /// measured when there is no previous call to reuse, when the sweep, the pixel format or
    /// stride, the tap distance or the alignment changed, and with the noise estimate on
    /// (it needs every slice of the stack).
    ///
    /// # Errors
    /// [`DffError`] as [`DepthFromFocus::compute`], and [`DffError::ChangedLength`] when
    /// `changed` has not one flag per slice.
    pub fn compute_changed(
        &mut self,
        stack: &FocalStack<'_>,
        lens: &LensModel,
        changed: &[bool],
        out_depth_m: &mut [f32],
        out_confidence: &mut [f32],
    ) -> Result<(DffStats, ChangedStats), DffError> {
        let (n, got) = (stack.slices(), changed.len());
        if got != n {
            return Err(DffError::ChangedLength { got, slices: n });
        }
        if self.cfg.estimate_noise {
            return self.compute_all(stack, lens, out_depth_m, out_confidence);
        }
        let pre = self.prologue(stack, lens, out_depth_m.len(), out_confidence.len())?;
        let inputs = SliceInputs::new(stack, &pre, &self.cfg, &self.align_x0, &self.align_fx);
        let key = PlanesKey {
            controls: stack.controls.to_vec(),
            lens: *lens,
            format: stack.format,
            row_stride_bytes: stack.row_stride_bytes,
            step: pre.step,
            alignment: inputs.alignment.map(|(_, s)| s.to_vec()),
        };
        let fresh = self.planes_key.as_ref() != Some(&key);
        if fresh {
            self.planes
                .resize_with(self.strips.len(), StripPlanes::default);
        }
        let (measured, touched) = touched(changed, fresh);
        let w = self.width;
        let cfg = &self.cfg;
        let chunk = STRIP_ROWS * w;
        let arch = self.arch;
        let finish = Finish::new(cfg, pre.noise_sum, pre.far, n);
        let map = PeakMap::new(stack.controls, lens, cfg.interpolation);
        let (strips, planes) = (&mut self.strips, &mut self.planes);
        let (stats, rescanned) = self.pool.install(|| {
            strips
                .par_iter_mut()
                .zip(planes.par_iter_mut())
                .zip(out_depth_m.par_chunks_mut(chunk))
                .zip(out_confidence.par_chunks_mut(chunk))
                .zip(self.peak_control.par_chunks_mut(chunk))
                .map(|((((strip, planes), depth), conf), peak)| {
                    let rescanned = arch.dispatch(ChangedPass {
                        strip: &mut *strip,
                        planes,
                        inputs,
                        changed,
                        touched: &touched,
                        fresh,
                        map: &map,
                    });
                    let len = (strip.r1 - strip.r0) * w;
                    let k = finish.far.index as usize;
                    let summary = Summary {
                        best: &strip.best[..len],
                        idx: &strip.best_idx,
                        sum: &strip.sum,
                        far: &planes.planes[k * len..(k + 1) * len],
                        control: &planes.mapped_control,
                        inverse_m: &planes.mapped_inverse_m,
                    };
                    let stats = arch.dispatch(FinishPass {
                        summary: &summary,
                        cfg,
                        finish: &finish,
                        out: (depth, conf, peak),
                    });
                    (stats, rescanned)
                })
                .reduce(
                    || (DffStats::default(), 0),
                    |(mut a, ra), (b, rb)| {
                        a.add(&b);
                        (a, ra + rb)
                    },
                )
        });
        self.planes_key = Some(key);
        let changed = ChangedStats {
            measured,
            rescanned,
        };
        Ok((stats, changed))
    }
}

impl DepthFromFocus {
    /// [`DepthFromFocus::compute`], forgetting the kept planes.
    fn compute_all(
        &mut self,
        stack: &FocalStack<'_>,
        lens: &LensModel,
        out_depth_m: &mut [f32],
        out_confidence: &mut [f32],
    ) -> Result<(DffStats, ChangedStats), DffError> {
        self.planes_key = None;
        let stats = self.compute(stack, lens, out_depth_m, out_confidence)?;
        let changed = ChangedStats {
            measured: stack.slices(),
            rescanned: 0,
        };
        Ok((stats, changed))
    }
}

/// The slices to measure, and per slice `k` whether a slice in `k − 1 ..= k + 1` is one of
/// them (all, when `fresh`).
fn touched(changed: &[bool], fresh: bool) -> (usize, Vec<bool>) {
    let n = changed.len();
    let measured = if fresh {
        n
    } else {
        changed.iter().filter(|&&c| c).count()
    };
    let touched = (0..n)
        .map(|k| fresh || changed[k.saturating_sub(1)..(k + 2).min(n)].contains(&true))
        .collect();
    (measured, touched)
}

/// One strip of [`DepthFromFocus::compute_changed`], SIMD-dispatched like the full pass.
struct ChangedPass<'a> {
    strip: &'a mut Strip,
    planes: &'a mut StripPlanes,
    inputs: SliceInputs<'a>,
    changed: &'a [bool],
    /// Per slice `k`: whether a slice in `k − 1 ..= k + 1` is measured by this call.
    touched: &'a [bool],
    fresh: bool,
    map: &'a PeakMap,
}

impl ChangedPass<'_> {
    /// Measures slice `s` of this strip into `out` (`rows × width`).
    #[inline(always)]
    fn measure_into(&mut self, s: usize, out: &mut [f32]) {
        let w = self.inputs.geom.width;
        let (r0, r1) = (self.strip.r0, self.strip.r1);
        let mut sink = BufferSink { out, width: w, r0 };
        self.inputs.measure(
            s,
            (r0, r1),
            &mut self.strip.scratch,
            &mut self.strip.warp,
            &mut sink,
        );
    }

    /// Maps afresh the peak of every pixel whose best slice changed, or whose best slice or
    /// a neighbour of it was measured (the offset between slices moved); every pixel when
    /// `fresh`. The others keep their mapping: this is where a rolling update saves most of
    /// the finish.
    #[inline(always)]
    fn remap(&mut self, planes: &[f32], len: usize) {
        let strip = &*self.strip;
        let p = &mut *self.planes;
        // (When `fresh`, every slice counts as measured: every pixel is mapped.)
        p.mapped_idx.resize(len, u32::MAX);
        p.mapped_control.resize(len, f32::NAN);
        p.mapped_inverse_m.resize(len, f32::NAN);
        for i in 0..len {
            let k = strip.best_idx[i];
            if p.mapped_idx[i] == k && !self.touched[k as usize] {
                continue;
            }
            let at = |k: u32| planes[k as usize * len + i];
            let (control, inverse_m) = self.map.peak(k, strip.best[i], || (at(k - 1), at(k + 1)));
            p.mapped_idx[i] = k;
            p.mapped_control[i] = control;
            p.mapped_inverse_m[i] = inverse_m;
        }
    }
}

impl WithSimd for ChangedPass<'_> {
    /// Pixels rescanned.
    type Output = u64;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(mut self, _simd: S) -> u64 {
        let n = self.inputs.stack.slices();
        let len = (self.strip.r1 - self.strip.r0) * self.inputs.geom.width;
        let mut planes = std::mem::take(&mut self.planes.planes);
        let mut incoming = std::mem::take(&mut self.planes.incoming);
        let mut rescans = std::mem::take(&mut self.planes.rescans);
        let mut rescanned = 0;
        if self.fresh {
            planes.resize(n * len, 0.0);
            for (s, plane) in planes.chunks_exact_mut(len).enumerate() {
                self.measure_into(s, plane);
            }
            fold_all(self.strip, &planes, n, len);
        } else {
            incoming.resize(len, 0.0);
            for s in (0..n).filter(|&s| self.changed[s]) {
                self.measure_into(s, &mut incoming);
                let update = (s, incoming.as_slice());
                rescanned += replace_slice(self.strip, &mut planes, n, update, &mut rescans);
            }
        }
        if self.fresh || self.changed[0] {
            exact_sums(self.strip, &planes, n, len);
        }
        self.remap(&planes, len);
        self.planes.planes = planes;
        self.planes.incoming = incoming;
        self.planes.rescans = rescans;
        rescanned
    }
}

/// Every pixel's best slice from the planes, the first maximum winning as in the full pass
/// (the sums are [`exact_sums`]').
#[inline(always)]
fn fold_all(strip: &mut Strip, planes: &[f32], n: usize, len: usize) {
    strip.best[..len].copy_from_slice(&planes[..len]);
    strip.best_idx[..len].fill(0);
    for s in 1..n {
        let row = &planes[s * len..(s + 1) * len];
        let s32 = u32::try_from(s).unwrap_or(u32::MAX);
        for ((b, i), &f) in strip.best[..len]
            .iter_mut()
            .zip(&mut strip.best_idx[..len])
            .zip(row)
        {
            if f > *b {
                *b = f;
                *i = s32;
            }
        }
    }
}

/// The sums recomputed from the planes in slice order (as the full pass adds them).
#[inline(always)]
fn exact_sums(strip: &mut Strip, planes: &[f32], n: usize, len: usize) {
    strip.sum[..len].copy_from_slice(&planes[..len]);
    for s in 1..n {
        for (sum, &f) in strip.sum[..len]
            .iter_mut()
            .zip(&planes[s * len..(s + 1) * len])
        {
            *sum += f;
        }
    }
}

/// Pixels [`replace_slice`] updates between two checks for a fallen best.
const REPLACE_CHUNK: usize = 16;

/// Puts slice `s`'s new measure (`incoming`) into its plane and updates best, index and
/// sum; returns the pixels whose curve was scanned again (`rescans`: their scratch).
#[inline(always)]
fn replace_slice(
    strip: &mut Strip,
    planes: &mut [f32],
    n: usize,
    (s, incoming): (usize, &[f32]),
    rescans: &mut Vec<usize>,
) -> u64 {
    let len = incoming.len();
    let s32 = u32::try_from(s).unwrap_or(u32::MAX);
    rescans.clear();
    {
        let plane = &mut planes[s * len..(s + 1) * len];
        let (best, idx, sum) = (
            &mut strip.best[..len],
            &mut strip.best_idx[..len],
            &mut strip.sum[..len],
        );
        // Chunk by chunk, free of branches within a chunk (so it compiles to vector code),
        // noting the chunks where a pixel's best slice lost value; those pixels are listed
        // after.
        for c0 in (0..len).step_by(REPLACE_CHUNK) {
            let c1 = (c0 + REPLACE_CHUNK).min(len);
            let mut fell = false;
            for p in c0..c1 {
                let (old, new, b, i) = (plane[p], incoming[p], best[p], idx[p]);
                sum[p] += new - old;
                // The first maximum wins, as in the full pass.
                #[expect(
                    clippy::float_cmp,
                    reason = "a tie of identical values decides the index"
                )]
                let take = new > b || (new == b && s32 < i);
                best[p] = if take { new } else { b };
                idx[p] = if take { s32 } else { i };
                fell |= !take && i == s32 && new < old;
                plane[p] = new;
            }
            if fell {
                // The chunk's old values are gone: a pixel whose best is this slice and no
                // longer its best value is one whose best value fell.
                for p in c0..c1 {
                    if idx[p] == s32 && plane[p] < best[p] {
                        rescans.push(p);
                    }
                }
            }
        }
    }
    // Plane by plane over the listed pixels, not pixel by pixel across the planes: each plane
    // is then read in increasing pixel order (a pixel's slices lie a plane apart).
    for &p in rescans.iter() {
        strip.best[p] = planes[p];
        strip.best_idx[p] = 0;
    }
    for k in 1..n {
        let plane = &planes[k * len..(k + 1) * len];
        let k32 = u32::try_from(k).unwrap_or(u32::MAX);
        for &p in rescans.iter() {
            if plane[p] > strip.best[p] {
                strip.best[p] = plane[p];
                strip.best_idx[p] = k32;
            }
        }
    }
    rescans.len() as u64
}

#[cfg(test)]
#[expect(
    clippy::many_single_char_names,
    clippy::cast_possible_truncation,
    clippy::cast_precision_loss,
    reason = "image tests read best with w, h, d, c and small sizes cast freely"
)]
mod tests {
    use super::*;
    use crate::{synthetic, DffParams};

    /// Two stacks of the same sweep: a scene at one depth layout and at another.
    fn stacks(w: usize, h: usize, controls: &[i32]) -> (Vec<u8>, Vec<u8>) {
        let lens = synthetic::lens(100);
        let tex = synthetic::texture(w, h, 4);
        let near: Vec<f32> = (0..w * h)
            .map(|i| if i % w < w / 2 { 0.5 } else { 1.3 })
            .collect();
        let moved: Vec<f32> = (0..w * h)
            .map(|i| if i % w < w / 3 { 0.8 } else { 1.3 })
            .collect();
        (
            synthetic::render_stack(&tex, w, h, &near, &lens, controls, 1.0, 1),
            synthetic::render_stack(&tex, w, h, &moved, &lens, controls, 1.0, 2),
        )
    }

    fn full(stack: &[u8], w: usize, h: usize, controls: &[i32]) -> (Vec<f32>, Vec<f32>, DffStats) {
        let mut dff = DepthFromFocus::new(w as u32, h as u32, DffParams::default()).unwrap();
        let view = FocalStack::packed(stack, w as u32, h as u32, controls).unwrap();
        let (mut d, mut c) = (vec![0.0; w * h], vec![0.0; w * h]);
        let stats = dff
            .compute(&view, &synthetic::lens(100), &mut d, &mut c)
            .unwrap();
        (d, c, stats)
    }

    #[test]
    fn replacing_slices_one_by_one_gives_the_full_computation_of_the_result() {
        let (w, h) = (96, 150); // three strips
        let controls: Vec<i32> = (0..12).map(|i| i * 100 / 11).collect();
        let frame = w * h * 3;
        let (a, b) = stacks(w, h, &controls);
        let lens = synthetic::lens(100);
        let mut dff = DepthFromFocus::new(w as u32, h as u32, DffParams::default()).unwrap();
        let (mut d, mut c) = (vec![0.0; w * h], vec![0.0; w * h]);
        let n = controls.len();
        let view = FocalStack::packed(&a, w as u32, h as u32, &controls).unwrap();
        let (stats, ch) = dff
            .compute_changed(&view, &lens, &vec![false; n], &mut d, &mut c)
            .unwrap();
        assert_eq!(ch.measured, n, "the first stack is measured whole");
        let (fd, fc, fs) = full(&a, w, h, &controls);
        assert_eq!((d.clone(), c.clone(), stats), (fd, fc, fs));
        // The rolling stack: slices of `b` replace those of `a` one at a time, from the far
        // end down, the way a descending sweep refreshes them; slice 0 comes last.
        let mut rolling = a.clone();
        let mut rescanned = 0;
        for s in (0..n).rev() {
            rolling[s * frame..(s + 1) * frame].copy_from_slice(&b[s * frame..(s + 1) * frame]);
            let mut changed = vec![false; n];
            changed[s] = true;
            let view = FocalStack::packed(&rolling, w as u32, h as u32, &controls).unwrap();
            let (stats, ch) = dff
                .compute_changed(&view, &lens, &changed, &mut d, &mut c)
                .unwrap();
            assert_eq!(ch.measured, 1);
            rescanned += ch.rescanned;
            let (fd, fc, fs) = full(&rolling, w, h, &controls);
            if s == 0 {
                // Slice 0 refreshed the sums: exactly the full computation.
                assert_eq!((&d, &c, stats), (&fd, &fc, fs), "after slice 0");
            } else {
                // Only the carried sums' rounding differs.
                let same = d
                    .iter()
                    .zip(&fd)
                    .filter(|(x, y)| (*x - *y).abs() <= 1e-5 * y.abs())
                    .count();
                assert!(
                    same as f64 >= 0.999 * (w * h) as f64,
                    "slice {s}: {same} of {}",
                    w * h
                );
                assert!(
                    stats.valid.abs_diff(fs.valid) <= (w * h / 1000) as u64,
                    "slice {s}"
                );
            }
        }
        assert!(rescanned > 0, "the scene changed under some best slices");
    }

    #[test]
    fn a_new_sweep_or_a_wrong_change_list_measures_afresh_or_is_refused() {
        let (w, h) = (64, 48);
        let controls: Vec<i32> = (0..8).map(|i| i * 100 / 7).collect();
        let (a, _) = stacks(w, h, &controls);
        let lens = synthetic::lens(100);
        let mut dff = DepthFromFocus::new(w as u32, h as u32, DffParams::default()).unwrap();
        let (mut d, mut c) = (vec![0.0; w * h], vec![0.0; w * h]);
        let view = FocalStack::packed(&a, w as u32, h as u32, &controls).unwrap();
        dff.compute_changed(&view, &lens, &[false; 8], &mut d, &mut c)
            .unwrap();
        let e = dff
            .compute_changed(&view, &lens, &[false; 7], &mut d, &mut c)
            .unwrap_err();
        assert!(e.to_string().contains("one flag per slice"), "{e}");
        let (_, ch) = dff
            .compute_changed(&view, &lens, &[false; 8], &mut d, &mut c)
            .unwrap();
        assert_eq!(ch.measured, 0, "nothing changed, nothing measured");
        // Another sweep (the controls moved): every slice measured again.
        let other: Vec<i32> = controls.iter().map(|c| c + 1).collect();
        let view = FocalStack::packed(&a, w as u32, h as u32, &other).unwrap();
        let (_, ch) = dff
            .compute_changed(&view, &lens, &[false; 8], &mut d, &mut c)
            .unwrap();
        assert_eq!(ch.measured, 8);
    }
}
