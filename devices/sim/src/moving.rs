//! The moving part of a [`Scenario`]: each frame, every object rasterised where the camera
//! sees it at the frame's time (exact pixel coverage of its face), defocused for the focus in
//! effect and composited over the cached rendering of the static background; the frame's
//! exact depth beside it. When the camera moves, the background wall is one more such layer,
//! composited first.

use focusd_core::geometry::Intrinsics;

use crate::render::{CompositeScratch, LayeredRenderer, MovingLayer};
use crate::scenario::Scenario;
use crate::texture::Texture;

/// Moving objects of one camera and the buffers of their per-frame compositing.
#[derive(Debug)]
pub(crate) struct Movers {
    scenario: Scenario,
    /// One per object, then the wall's when the camera moves.
    textures: Vec<Texture>,
    /// The frame's intrinsics at control min (before breathing).
    intrinsics: Intrinsics,
    margin: usize,
    work: CompositeScratch,
    /// One layer per object, far to near at the last frame.
    layers: Vec<MovingLayer>,
    /// The composited noise-free frame.
    pub(crate) target: Vec<u16>,
    /// Exact depth of the last frame, metres.
    pub(crate) truth_m: Vec<f32>,
}

/// One object's face (or a moving camera's wall) at a moment: its depth and where it covers
/// the frame.
struct Face {
    /// Its texture in [`Movers::textures`].
    index: usize,
    depth_m: f64,
    /// Image extent `[u0, v0, u1, v1]` in frame pixels (pixel centres at integers).
    extent_px: [f64; 4],
    size_m: [f64; 2],
    /// Where texture coordinate 0 lies, metres, camera-relative plane coordinates: an
    /// object's left/top edge (its texture spans it once); the wall's point in front of the
    /// camera's start (its texture tiles, as on the static wall).
    origin_m: [f64; 2],
    tiled: bool,
}

/// Overlap of the pixel `[c − ½, c + ½]` with `[lo, hi]`.
fn overlap(c: f64, lo: f64, hi: f64) -> f64 {
    ((c + 0.5).min(hi) - (c - 0.5).max(lo)).max(0.0)
}

impl Movers {
    pub(crate) fn new(scenario: Scenario, intrinsics: Intrinsics, margin: usize) -> Self {
        let mut textures = scenario.object_textures(&intrinsics);
        if scenario.moving_wall_m(&intrinsics, 0.0).is_some() {
            textures.extend(
                scenario
                    .static_scene(&intrinsics)
                    .textures
                    .into_iter()
                    .take(1),
            );
        }
        Self {
            scenario,
            textures,
            intrinsics,
            margin,
            work: CompositeScratch::default(),
            layers: Vec::new(),
            target: Vec::new(),
            truth_m: Vec::new(),
        }
    }

    /// Every object's face at scene time `t_s` with magnification `mag`, far to near.
    fn faces(&self, t_s: f64, mag: f64) -> Vec<Face> {
        let k = &self.intrinsics;
        let (fx, fy) = (k.fx * mag, k.fy * mag);
        let face = |index: usize, [x, y, z]: [f64; 3], size_m: [f64; 2], tiled: bool| {
            let [hx, hy] = size_m.map(|s| s / 2.0);
            Face {
                index,
                depth_m: z,
                extent_px: [
                    k.cx + fx * (x - hx) / z,
                    k.cy + fy * (y - hy) / z,
                    k.cx + fx * (x + hx) / z,
                    k.cy + fy * (y + hy) / z,
                ],
                size_m,
                origin_m: if tiled { [x, y] } else { [x - hx, y - hy] },
                tiled,
            }
        };
        let objects = &self.scenario.objects;
        let mut faces: Vec<Face> = objects
            .iter()
            .enumerate()
            .map(|(index, o)| {
                face(
                    index,
                    self.scenario.relative_centre_m(index, t_s),
                    o.size_m,
                    false,
                )
            })
            .collect();
        if let Some((centre, side)) = self.scenario.moving_wall_m(k, t_s) {
            faces.push(face(objects.len(), centre, [side, side], true));
        }
        faces.sort_by(|a, b| b.depth_m.total_cmp(&a.depth_m));
        faces
    }

    /// The face's pixels in the renderer's padded grid, premultiplied by their coverage, as
    /// far beyond the frame as a blur of radius `reach_px` brings them into it, into `layer`.
    fn rasterise(&self, f: &Face, mag: f64, reach_px: f64, layer: &mut MovingLayer) {
        let k = &self.intrinsics;
        let (fx, fy) = (k.fx * mag, k.fy * mag);
        let m = self.margin as f64;
        let (pw, ph) = (
            k.width as usize + 2 * self.margin,
            k.height as usize + 2 * self.margin,
        );
        let [u0, v0, u1, v1] = f.extent_px;
        let tex = &self.textures[f.index];
        let reach = (reach_px.ceil() + 2.0).min(m);
        let clamp_px =
            |v: f64, n: usize| (v + m).clamp(m - reach, n as f64 - 1.0 - (m - reach)) as usize;
        let (x_lo, x_hi) = (
            clamp_px((u0 - 0.5).floor(), pw),
            clamp_px((u1 + 0.5).ceil(), pw),
        );
        let (y_lo, y_hi) = (
            clamp_px((v0 - 0.5).floor(), ph),
            clamp_px((v1 + 0.5).ceil(), ph),
        );
        // Everything but the shading separates into a column and a row factor.
        let axis = |lo: usize,
                    hi: usize,
                    c_px: f64,
                    f_px: f64,
                    e0: f64,
                    e1: f64,
                    origin: f64,
                    size: f64,
                    x: bool| {
            (lo..=hi)
                .map(|p| {
                    let at = p as f64 - m;
                    let d = (at - c_px) / f_px;
                    let t = (d * f.depth_m - origin) / size;
                    let t = if f.tiled { t } else { t.clamp(0.0, 1.0) };
                    (overlap(at, e0, e1), d * d, tex.axis_taps(t, x))
                })
                .collect::<Vec<_>>()
        };
        let cols = axis(
            x_lo,
            x_hi,
            k.cx,
            fx,
            u0,
            u1,
            f.origin_m[0],
            f.size_m[0],
            true,
        );
        let rows = axis(
            y_lo,
            y_hi,
            k.cy,
            fy,
            v0,
            v1,
            f.origin_m[1],
            f.size_m[1],
            false,
        );
        layer.reset(f.depth_m);
        for (py, &(cy, dy2, ty)) in (y_lo..=y_hi).zip(&rows) {
            if cy <= 0.0 {
                continue;
            }
            for (px, &(cx, dx2, tx)) in (x_lo..=x_hi).zip(&cols) {
                let cov = (cx * cy) as f32;
                if cov <= 0.0 {
                    continue;
                }
                let c = tex.sample_taps(tx, ty);
                // The static scene's headlight shading, 0.7 + 0.3 · cos(incidence).
                let shade = (0.7 + 0.3 / (1.0 + dx2 + dy2).sqrt()) as f32 * cov;
                layer.push(px, py, pw, [c[0] * shade, c[1] * shade, c[2] * shade, cov]);
            }
        }
    }

    /// Composites every object at scene time `t_s` over `background` (the static scene's
    /// noise-free frame for `control`) into `target`.
    pub(crate) fn composite(
        &mut self,
        renderer: &LayeredRenderer,
        background: &[u16],
        control: f64,
        t_s: f64,
        mag: f64,
    ) {
        let lens = renderer.lens();
        let mut layers = std::mem::take(&mut self.layers);
        let faces = self.faces(t_s, mag);
        layers.resize_with(faces.len(), MovingLayer::default);
        for (f, layer) in faces.iter().zip(&mut layers) {
            let r = lens.blur_diameter_px_at_inverse_depth(1.0 / f.depth_m, control) / 2.0;
            self.rasterise(f, mag, r, layer);
        }
        self.target.clear();
        self.target.extend_from_slice(background);
        renderer.composite_over(&layers, control, &mut self.target, &mut self.work);
        self.layers = layers;
    }

    /// The exact depth at scene time `t_s` with magnification `mag`: the static scene's
    /// (`static_m`) with every object's face where it covers at least half a pixel.
    pub(crate) fn update_truth(&mut self, static_m: &[f32], t_s: f64, mag: f64) {
        self.truth_m.clear();
        self.truth_m.extend_from_slice(static_m);
        let (w, h) = (
            self.intrinsics.width as usize,
            self.intrinsics.height as usize,
        );
        for f in self.faces(t_s, mag) {
            let [u0, v0, u1, v1] = f.extent_px;
            let lo = |v: f64| (v - 0.5).floor().max(0.0) as usize;
            let (x0, y0) = (lo(u0), lo(v0));
            let (x1, y1) = (
                ((u1 + 0.5).ceil().max(0.0) as usize).min(w),
                ((v1 + 0.5).ceil().max(0.0) as usize).min(h),
            );
            for y in y0..y1 {
                let cy = overlap(y as f64, v0, v1);
                for x in x0..x1 {
                    if overlap(x as f64, u0, u1) * cy >= 0.5 {
                        let d = &mut self.truth_m[y * w + x];
                        // Objects are drawn over the background: nearer than it by
                        // construction, and the nearest object last.
                        *d = f.depth_m as f32;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::noise::to_mean_u16;
    use crate::render::{blur_margin_px, View};
    use crate::scene::Plane;
    use crate::{LensPreset, SceneKind, SimCamera, SimRig};
    use focusd_core::device::Camera;

    const STILL_BOX: &str = r#"
[background]
kind = "wall"
depth-m = 3.0
[[objects]]
name = "box"
size-m = [0.4, 0.3]
texture = "checker"
start-m = [0.1, -0.05, 1.2]
velocity-m-per-s = [0.0, 0.0, 0.0]
"#;

    fn rig(scenario: Scenario) -> SimRig {
        SimRig {
            width: 160,
            height: 120,
            preset: LensPreset::Dslr,
            realtime: false,
            read_noise: 0.0,
            shot_noise: false,
            settle_frames: 0,
            scene: SceneKind::Scenario(scenario),
            ..SimRig::default()
        }
    }

    fn padded(k: &Intrinsics, margin: usize) -> Intrinsics {
        let mut p = *k;
        p.width += 2 * margin as u32;
        p.height += 2 * margin as u32;
        p.cx += margin as f64;
        p.cy += margin as f64;
        p
    }

    /// Each `controls` frame of a camera on `sc` (its first object still, where it starts)
    /// against the same scene rendered as a static one — the object a bounded plane of it,
    /// with the same texture: the mean |error| in DN per control, and the camera.
    fn against_static_render(sc: &Scenario, controls: &[i32]) -> (Vec<f64>, SimCamera) {
        let cfg = rig(sc.clone());
        let mut cam = SimCamera::new(&cfg).unwrap();
        let k = cam.intrinsics();
        let lens = cfg.lens_model();
        let mut scene = sc.static_scene(&k);
        let o = &sc.objects[0];
        let mut face = Plane::oriented(o.start_m, 0.0, 0.0, Some(o.size_m.map(|s| s / 2.0)), 1);
        face.texture_span_m = o.size_m;
        scene.planes.push(face);
        scene.textures.push(sc.object_textures(&k).remove(0));
        let margin = blur_margin_px(&lens, 0.42, 6.0);
        let view: View = scene.render_pinhole(&padded(&k, margin));
        let reference = LayeredRenderer::with_margin(&view, margin, &lens, 1.0);
        let px = (k.width * k.height) as usize;
        let mut frame = vec![0u8; px * 3];
        let errors = controls
            .iter()
            .map(|&control| {
                cam.set_sweep_control(control).unwrap();
                cam.next_frame(&mut frame).unwrap();
                let want = to_mean_u16(&reference.render(f64::from(control)));
                frame
                    .iter()
                    .zip(&want)
                    .map(|(&a, &b)| (f64::from(a) - f64::from(b) / 256.0).abs())
                    .sum::<f64>()
                    / (px * 3) as f64
            })
            .collect();
        (errors, cam)
    }

    #[test]
    fn a_still_object_composited_per_frame_matches_it_rendered_as_static_scene() {
        let sc = Scenario::parse(STILL_BOX, 5).unwrap();
        let controls = [0, 60, 150, 250];
        let (errors, cam) = against_static_render(&sc, &controls);
        let k = cam.intrinsics();
        for (control, mae) in controls.into_iter().zip(errors) {
            // Control 60 focuses near the box's 1.2 m.
            // Edge pixels differ (fractional coverage here, a centre ray there): 0.5 DN with
            // the box nearly in focus (control 60). Radii above 2 px take a coarser reduced
            // grid here than in the static renderer: up to 1.75 DN (0.7 % of full scale).
            let bound = if control == 60 { 0.6 } else { 2.0 };
            assert!(mae < bound, "control {control}: mean |error| {mae:.3} DN");
        }
        // Its exact depth: the face where it covers, the wall elsewhere.
        let gt = cam.ground_truth_depth_m().unwrap();
        let centre = |x: f64, y: f64| {
            let u = (k.cx + k.fx * x / 1.2).round() as usize;
            let v = (k.cy + k.fy * y / 1.2).round() as usize;
            gt[v * k.width as usize + u]
        };
        assert!((centre(0.1, -0.05) - 1.2).abs() < 1e-6);
        assert!((gt[0] - 3.0).abs() < 1e-6);
        let covered = gt.iter().filter(|&&d| (d - 1.2).abs() < 1e-6).count() as f64;
        let area = (k.fx * 0.4 / 1.2) * (k.fy * 0.3 / 1.2);
        assert!(
            (covered / area - 1.0).abs() < 0.05,
            "{covered} px vs {area:.0}"
        );
    }

    #[test]
    fn an_approaching_object_is_where_its_scenario_says_at_every_frame() {
        let text = STILL_BOX
            .replace(
                "velocity-m-per-s = [0.0, 0.0, 0.0]",
                "velocity-m-per-s = [0.0, 0.0, -0.6]",
            )
            .replace(
                "start-m = [0.1, -0.05, 1.2]",
                "start-m = [0.0, 0.0, 2.4]\nduration-s = 3.0",
            )
            .replace("size-m = [0.4, 0.3]", "size-m = [0.16, 0.12]");
        let sc = Scenario::parse(&text, 1).unwrap();
        let cfg = rig(sc.clone());
        let mut cam = SimCamera::new(&cfg).unwrap();
        let k = cam.intrinsics();
        let mut frame = vec![0u8; (k.width * k.height * 3) as usize];
        let mut last_area = 0;
        for n in 0..90u32 {
            cam.next_frame(&mut frame).unwrap();
            let t = f64::from(n) / cfg.fps;
            assert!((cam.scene_time_s() - t).abs() < 1e-9);
            let z = sc.objects[0].centre_at_m(1, 0, t)[2];
            assert!((z - (2.4 - 0.6 * t)).abs() < 1e-9);
            let gt = cam.ground_truth_depth_m().unwrap();
            let mid = gt[(k.height / 2 * k.width + k.width / 2) as usize];
            assert!((f64::from(mid) - z).abs() < 1e-5, "frame {n}: {mid} vs {z}");
            let area = gt.iter().filter(|&&d| d < 2.99).count();
            assert!(area >= last_area, "the face grows as it nears");
            last_area = area;
        }
        // 1/z² growth: at 0.62 m (frame 89, t = 2.97 s) the face is 3.75× its size at 1.2 m.
        let at_1_2_m = (k.fx * 0.16 / 1.2) * (k.fy * 0.12 / 1.2);
        assert!(
            last_area as f64 > 3.0 * at_1_2_m,
            "{last_area} px vs {at_1_2_m:.0} at 1.2 m ({k:?})"
        );
    }

    const MOVING_CAMERA: &str = r#"
[background]
kind = "wall"
depth-m = 3.0
[[objects]]
name = "box"
size-m = [0.16, 0.12]
texture = "checker"
start-m = [0.04, -0.02, 1.2]
velocity-m-per-s = [0.0, 0.0, 0.0]
[camera]
velocity-m-per-s = [0.0, 0.0, 0.6]
start-s = 0.5
duration-s = 1.0
"#;

    /// Mean |a − b| in DN of two 8-bit frames over the columns `xs` and rows `ys` of `a`,
    /// `b` read `dx` columns to the right.
    fn mae_shifted(
        a: &[u8],
        b: &[u8],
        width: usize,
        xs: std::ops::Range<usize>,
        ys: std::ops::Range<usize>,
        dx: isize,
    ) -> f64 {
        let mut sum = 0.0;
        let mut n = 0usize;
        for y in ys {
            for x in xs.clone() {
                let xb = x.checked_add_signed(dx).unwrap();
                for c in 0..3 {
                    let (p, q) = (a[(y * width + x) * 3 + c], b[(y * width + xb) * 3 + c]);
                    sum += f64::from(p.abs_diff(q));
                    n += 1;
                }
            }
        }
        sum / n as f64
    }

    #[test]
    fn a_moving_camera_sees_the_wall_as_its_static_scene_before_it_moves() {
        // The wall composited as a moving layer, with the camera still at its start, against
        // the cached static render of the same wall (the layer it replaces).
        let sc = Scenario::parse(MOVING_CAMERA, 2).unwrap();
        let controls = [0, 60, 150, 250];
        let (errors, cam) = against_static_render(&sc, &controls);
        assert!(cam.scene_time_s() < 0.5, "the camera has not started");
        for (control, mae) in controls.into_iter().zip(errors) {
            // Control 0 focuses far: the wall nearly sharp, its texture's phase and shading
            // those of the static wall (a 1 cm shift of the layer gives 5.2 DN here). Blurred,
            // the layer takes the moving path (a separable kernel, the reduced grid above 2 px
            // radius) where the static wall took the disc: 1.2–1.4 DN here.
            let bound = if control == 0 { 1.0 } else { 1.5 };
            assert!(mae < bound, "control {control}: mean |error| {mae:.3} DN");
        }
    }

    #[test]
    fn a_camera_driving_forward_brings_wall_and_box_nearer_at_its_speed() {
        let sc = Scenario::parse(MOVING_CAMERA, 2).unwrap();
        let cfg = rig(sc.clone());
        let mut cam = SimCamera::new(&cfg).unwrap();
        let k = cam.intrinsics();
        let w = k.width as usize;
        let mut frame = vec![0u8; (k.width * k.height * 3) as usize];
        let box_area = |gt: &[f32], z: f64| {
            gt.iter()
                .filter(|&&d| (f64::from(d) - z).abs() < 1e-5)
                .count() as f64
        };
        for n in 0..60u32 {
            cam.next_frame(&mut frame).unwrap();
            let t = f64::from(n) / cfg.fps;
            let travelled = 0.6 * (t - 0.5).clamp(0.0, 1.0);
            let gt = cam.ground_truth_depth_m().unwrap();
            // The wall everywhere outside the box (a corner), the box at its centre's pixel.
            assert!(
                (f64::from(gt[0]) - (3.0 - travelled)).abs() < 1e-5,
                "frame {n}: wall {} m",
                gt[0]
            );
            let z = 1.2 - travelled;
            let u = (k.cx + k.fx * 0.04 / z).round() as usize;
            let v = (k.cy - k.fy * 0.02 / z).round() as usize;
            assert!((f64::from(gt[v * w + u]) - z).abs() < 1e-5, "frame {n}");
            // Its image grows as 1/z².
            let area = (k.fx * 0.16 / z) * (k.fy * 0.12 / z);
            let got = box_area(gt, z);
            assert!(
                (got / area - 1.0).abs() < 0.08,
                "frame {n}: {got} px vs {area:.0}"
            );
        }
        assert!(
            (sc.camera_at_m(2.0)[2] - 0.6).abs() < 1e-12,
            "it stops after duration-s"
        );
    }

    #[test]
    fn a_camera_moving_sideways_shifts_near_and_far_by_their_parallax() {
        // To the right for 1 s, at the speed that moves the wall at 3 m 4 px left: the box at
        // 1.2 m moves 2.5 times as far, 10 px. The focus fixed: the same pixels, shifted.
        let k = rig(Scenario::parse(MOVING_CAMERA, 2).unwrap()).webcam_intrinsics();
        let vx = 4.0 * 3.0 / k.fx;
        let text = MOVING_CAMERA.replace(
            "velocity-m-per-s = [0.0, 0.0, 0.6]",
            &format!("velocity-m-per-s = [{vx}, 0.0, 0.0]"),
        );
        let sc = Scenario::parse(&text, 2).unwrap();
        let mut cam = SimCamera::new(&rig(sc)).unwrap();
        let (w, h) = (k.width as usize, k.height as usize);
        cam.set_sweep_control(60).unwrap();
        let mut before = vec![0u8; w * h * 3];
        let mut after = before.clone();
        cam.next_frame(&mut before).unwrap();
        while cam.scene_time_s() < 1.6 {
            cam.next_frame(&mut after).unwrap();
        }
        // A strip of wall above the box; the box's middle.
        let box_top = (k.cy - k.fy * 0.08 / 1.2) as usize;
        let wall_rows = 2..box_top - 6;
        let wall = mae_shifted(&after, &before, w, 12..w - 12, wall_rows.clone(), 4);
        let wall_unshifted = mae_shifted(&after, &before, w, 12..w - 12, wall_rows, 0);
        let u = (k.cx + k.fx * 0.04 / 1.2).round() as usize - 10;
        let v = (k.cy - k.fy * 0.02 / 1.2).round() as usize;
        let (cols, rows) = (u - 6..u + 6, v - 6..v + 6);
        let boxed = mae_shifted(&after, &before, w, cols.clone(), rows.clone(), 10);
        let box_unshifted = mae_shifted(&after, &before, w, cols, rows, 0);
        assert!(
            wall < 0.6,
            "wall shifted by 4 px: mean |error| {wall:.3} DN"
        );
        assert!(
            wall_unshifted > 4.0 * wall,
            "the wall moved: {wall_unshifted:.3} vs {wall:.3}"
        );
        assert!(boxed < 0.6, "box shifted by 10 px: {boxed:.3} DN");
        assert!(
            box_unshifted > 4.0 * boxed,
            "the box moved: {box_unshifted:.3} vs {boxed:.3}"
        );
    }
}
