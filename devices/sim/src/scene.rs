//! Scene geometry: textured planar rectangles and unbounded walls in the webcam frame
//! (`OpenCV` convention: x right, y down, z forward, metres), ray-cast for exact depth.

use focusd_core::geometry::Intrinsics;
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::render::View;
use crate::texture::{random_colour, Texture, TextureKind};

/// Nearest depth (m) a generated object plane may reach.
pub const OBJECT_MIN_DEPTH_M: f64 = 0.42;
/// Farthest depth (m) a generated object plane may reach.
pub const OBJECT_MAX_DEPTH_M: f64 = 3.7;
/// Depth (m) of the far wall seen through the doorway (beyond the Kinect's range).
pub const FAR_WALL_DEPTH_M: f64 = 6.0;
/// Depth given to pixels whose ray hits nothing (never happens with the generated walls).
pub const NO_HIT_DEPTH_M: f32 = 1000.0;

/// A plane through `centre_m` spanned by the unit vectors `axis_u`, `axis_v`.
#[derive(Debug, Clone, PartialEq)]
pub struct Plane {
    /// A point on the plane (the rectangle's centre), webcam frame, metres.
    pub centre_m: [f64; 3],
    /// Unit vector of the texture's u axis.
    pub axis_u: [f64; 3],
    /// Unit vector of the texture's v axis.
    pub axis_v: [f64; 3],
    /// Unit normal (`axis_u × axis_v`).
    pub normal: [f64; 3],
    /// Half width and half height of the rectangle in metres; `None`: unbounded.
    pub half_extent_m: Option<[f64; 2]>,
    /// A rectangular hole `[u0, v0, u1, v1]` in plane coordinates (m), e.g. a doorway.
    pub hole_m: Option<[f64; 4]>,
    /// Index into [`Scene::textures`].
    pub texture: usize,
    /// Metres of plane covered by one texture repeat (u, v); bounded planes: their size.
    pub texture_span_m: [f64; 2],
}

/// The nearest intersection of a ray with the scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Ray parameter: `point = origin + t · dir`.
    pub t: f64,
    /// Index of the plane hit.
    pub plane: usize,
    /// The point, webcam frame, metres.
    pub point_m: [f64; 3],
    /// Plane coordinates of the point (m from the centre along `axis_u`, `axis_v`).
    pub uv_m: [f64; 2],
    /// `|cos|` of the angle between the ray and the plane normal.
    pub cos_incidence: f64,
}

/// Static scene: planes plus their textures.
#[derive(Debug, Clone)]
pub struct Scene {
    /// All planes; order does not matter (the nearest hit wins).
    pub planes: Vec<Plane>,
    /// Textures referenced by the planes.
    pub textures: Vec<Texture>,
}

pub(crate) fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn axpy(a: f64, x: [f64; 3], y: [f64; 3]) -> [f64; 3] {
    [a * x[0] + y[0], a * x[1] + y[1], a * x[2] + y[2]]
}

impl Plane {
    /// A plane with the given centre and orientation: yaw about y, then pitch about x (rad).
    #[must_use]
    pub fn oriented(
        centre_m: [f64; 3],
        yaw_rad: f64,
        pitch_rad: f64,
        half_extent_m: Option<[f64; 2]>,
        texture: usize,
    ) -> Self {
        let (sy, cy) = yaw_rad.sin_cos();
        let (sp, cp) = pitch_rad.sin_cos();
        // R = Ry(yaw) · Rx(pitch); columns are the rotated x, y, z axes.
        let axis_u = [cy, 0.0, -sy];
        let axis_v = [sy * sp, cp, cy * sp];
        let normal = cross(axis_u, axis_v);
        let span = half_extent_m.map_or([1.0, 1.0], |h| [2.0 * h[0], 2.0 * h[1]]);
        Self {
            centre_m,
            axis_u,
            axis_v,
            normal,
            half_extent_m,
            hole_m: None,
            texture,
            texture_span_m: span,
        }
    }

    /// Intersects the ray `origin + t · dir`; returns `(t, u, v)` for `t > 1e-9` inside the
    /// rectangle and outside its hole.
    #[must_use]
    pub fn intersect(&self, origin: [f64; 3], dir: [f64; 3]) -> Option<(f64, f64, f64)> {
        let denom = dot(self.normal, dir);
        if denom.abs() < 1e-12 {
            return None;
        }
        let t = dot(self.normal, sub(self.centre_m, origin)) / denom;
        if t <= 1e-9 {
            return None;
        }
        let local = sub(axpy(t, dir, origin), self.centre_m);
        let u = dot(self.axis_u, local);
        let v = dot(self.axis_v, local);
        if let Some([hu, hv]) = self.half_extent_m {
            if u.abs() > hu || v.abs() > hv {
                return None;
            }
        }
        if let Some([u0, v0, u1, v1]) = self.hole_m {
            if u > u0 && u < u1 && v > v0 && v < v1 {
                return None;
            }
        }
        Some((t, u, v))
    }

    /// The four corners of a bounded plane.
    #[must_use]
    pub fn corners(&self) -> Option<[[f64; 3]; 4]> {
        let [hu, hv] = self.half_extent_m?;
        let at = |a: f64, b: f64| axpy(b, self.axis_v, axpy(a, self.axis_u, self.centre_m));
        Some([at(-hu, -hv), at(hu, -hv), at(hu, hv), at(-hu, hv)])
    }
}

impl Scene {
    /// Nearest hit of the ray `origin + t · dir` (any `dir` length).
    #[must_use]
    pub fn cast(&self, origin: [f64; 3], dir: [f64; 3]) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        for (i, p) in self.planes.iter().enumerate() {
            if let Some((t, u, v)) = p.intersect(origin, dir) {
                if best.is_none_or(|b| t < b.t) {
                    let len = dot(dir, dir).sqrt();
                    best = Some(Hit {
                        t,
                        plane: i,
                        point_m: axpy(t, dir, origin),
                        uv_m: [u, v],
                        cos_incidence: (dot(p.normal, dir) / len).abs(),
                    });
                }
            }
        }
        best
    }

    /// Whether anything lies strictly between `from` and `to` (a shadow test).
    #[must_use]
    pub fn occluded(&self, from: [f64; 3], to: [f64; 3]) -> bool {
        let dir = sub(to, from);
        self.planes.iter().any(|p| {
            p.intersect(from, dir)
                .is_some_and(|(t, _, _)| t > 1e-6 && t < 1.0 - 1e-6)
        })
    }

    /// Linear radiance of a hit: texture × a mild headlight shading `0.7 + 0.3 · cos`.
    #[must_use]
    pub fn shade(&self, hit: &Hit) -> [f32; 3] {
        let p = &self.planes[hit.plane];
        let tex = &self.textures[p.texture];
        let [su, sv] = p.texture_span_m;
        let (u, v) = match p.half_extent_m {
            Some([hu, hv]) => ((hit.uv_m[0] + hu) / su, (hit.uv_m[1] + hv) / sv),
            None => (hit.uv_m[0] / su, hit.uv_m[1] / sv),
        };
        let c = tex.sample(u, v);
        let s = 0.7 + 0.3 * hit.cos_incidence as f32;
        c.map(|x| x * s)
    }

    /// The all-in-focus pinhole view through `k` (distortion ignored): radiance and exact
    /// z-depth of the ray through every pixel centre.
    #[must_use]
    pub fn render_pinhole(&self, k: &Intrinsics) -> View {
        let (w, h) = (k.width as usize, k.height as usize);
        let mut rgb = Vec::with_capacity(w * h);
        let mut depth_m = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                let dir = [(x as f64 - k.cx) / k.fx, (y as f64 - k.cy) / k.fy, 1.0];
                if let Some(hit) = self.cast([0.0; 3], dir) {
                    rgb.push(self.shade(&hit));
                    depth_m.push(hit.point_m[2] as f32);
                } else {
                    rgb.push([0.0; 3]);
                    depth_m.push(NO_HIT_DEPTH_M);
                }
            }
        }
        View {
            width: w,
            height: h,
            rgb,
            depth_m,
        }
    }

    /// The seeded procedural scene, laid out for the webcam field of view of `k`: a far wall
    /// at 6 m, a textured wall at 3.8–4.3 m with a doorway onto it, and 5–7 textured object
    /// planes (about 40 % fronto-parallel, the rest slanted by 20–55° of yaw and up to 35° of
    /// pitch) at 0.42–3.7 m, occluding each other. One object is textureless; the others
    /// carry 1/f noise, dead leaves, stripes or checkers with up to two flat patches each.
    /// Texture resolution is about 1.3 texels per pixel at the plane's nearest point.
    #[must_use]
    #[expect(
        clippy::too_many_lines,
        reason = "one linear recipe; splitting it would scatter the random draws whose order \
                  defines every seed's scene"
    )]
    pub fn generate(seed: u64, k: &Intrinsics) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x005c_e9e5_eed0);
        let (w, h) = (f64::from(k.width), f64::from(k.height));
        let texels_for = |span_m: f64, depth_m: f64| {
            ((1.3 * k.fx * span_m / depth_m).ceil() as usize).clamp(16, 1024)
        };
        let mut planes = Vec::new();
        let mut textures = Vec::new();

        // Far wall behind the doorway.
        let far_span = 1.5;
        let n = texels_for(far_span, FAR_WALL_DEPTH_M);
        textures.push(Texture::generate(
            TextureKind::Fractal,
            n,
            n,
            true,
            &mut rng,
        ));
        let mut far = Plane::oriented([0.0, 0.0, FAR_WALL_DEPTH_M], 0.0, 0.0, None, 0);
        far.texture_span_m = [far_span, far_span];
        planes.push(far);

        // Back wall with a doorway.
        let z_wall = rng.gen_range(3.8..4.3);
        let half_x = z_wall * (w / 2.0) / k.fx;
        let half_y = z_wall * (h / 2.0) / k.fy;
        let door_w = rng.gen_range(0.15..0.3) * 2.0 * half_x;
        let door_h = rng.gen_range(0.35..0.7) * 2.0 * half_y;
        let door_u = rng.gen_range(-half_x + door_w / 2.0..half_x - door_w / 2.0);
        let door_v = rng.gen_range(-half_y + door_h / 2.0..half_y - door_h / 2.0);
        let wall_span = 1.4 * half_x;
        let n = texels_for(wall_span, z_wall);
        let kind = if rng.gen_bool(0.5) {
            TextureKind::Fractal
        } else {
            TextureKind::DeadLeaves
        };
        textures.push(Texture::generate(kind, n, n, true, &mut rng));
        let mut wall = Plane::oriented([0.0, 0.0, z_wall], 0.0, 0.0, None, 1);
        wall.texture_span_m = [wall_span, wall_span];
        wall.hole_m = Some([
            door_u - door_w / 2.0,
            door_v - door_h / 2.0,
            door_u + door_w / 2.0,
            door_v + door_h / 2.0,
        ]);
        planes.push(wall);

        let n_objects = rng.gen_range(5..=7usize);
        let flat_index = rng.gen_range(0..n_objects);
        let kinds = [
            TextureKind::Fractal,
            TextureKind::DeadLeaves,
            TextureKind::Stripes,
            TextureKind::Checker,
        ];
        for i in 0..n_objects {
            let inv = rng.gen_range(1.0 / 3.5..1.0 / 0.5);
            let d = 1.0 / inv;
            let px = rng.gen_range(0.1..0.9) * w;
            let py = rng.gen_range(0.1..0.9) * h;
            let centre = [(px - k.cx) / k.fx * d, (py - k.cy) / k.fy * d, d];
            let frac = rng.gen_range(0.18..0.45);
            let mut half_u = frac * w * d / k.fx / 2.0;
            let mut half_v = half_u * rng.gen_range(0.6..1.6);
            let (yaw, pitch) = if rng.gen_bool(0.4) {
                (0.0, 0.0)
            } else {
                let sign = |r: &mut ChaCha8Rng| if r.gen_bool(0.5) { 1.0 } else { -1.0 };
                (
                    sign(&mut rng) * rng.gen_range(20f64..55.0).to_radians(),
                    sign(&mut rng) * rng.gen_range(0f64..35.0).to_radians(),
                )
            };
            let kind = if i == flat_index {
                TextureKind::Flat
            } else {
                kinds[rng.gen_range(0..kinds.len())]
            };
            let patches = if kind == TextureKind::Flat {
                0
            } else {
                rng.gen_range(0..=2)
            };
            let patch_rects: Vec<([f64; 4], [f32; 3])> = (0..patches)
                .map(|_| {
                    let pw = rng.gen_range(0.15..0.35);
                    let ph = rng.gen_range(0.15..0.35);
                    let x0 = rng.gen_range(0.0..1.0 - pw);
                    let y0 = rng.gen_range(0.0..1.0 - ph);
                    ([x0, y0, x0 + pw, y0 + ph], random_colour(&mut rng))
                })
                .collect();
            // Shrink until every corner lies within the object depth range.
            let mut plane = None;
            for _ in 0..10 {
                let p = Plane::oriented(centre, yaw, pitch, Some([half_u, half_v]), 0);
                let ok = p.corners().is_some_and(|cs| {
                    cs.iter()
                        .all(|c| c[2] >= OBJECT_MIN_DEPTH_M && c[2] <= OBJECT_MAX_DEPTH_M)
                });
                if ok {
                    plane = Some(p);
                    break;
                }
                half_u *= 0.8;
                half_v *= 0.8;
            }
            let Some(mut plane) = plane else { continue };
            let nearest = plane
                .corners()
                .map_or(d, |cs| cs.iter().map(|c| c[2]).fold(f64::MAX, f64::min));
            let tw = texels_for(2.0 * half_u, nearest);
            let th = texels_for(2.0 * half_v, nearest);
            let mut tex = Texture::generate(kind, tw, th, false, &mut rng);
            for (rect, colour) in patch_rects {
                tex.paint_flat_patch(rect, colour);
            }
            plane.texture = textures.len();
            textures.push(tex);
            planes.push(plane);
        }
        Self { planes, textures }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn intrinsics() -> Intrinsics {
        Intrinsics {
            width: 64,
            height: 48,
            fx: 60.0,
            fy: 60.0,
            cx: 31.5,
            cy: 23.5,
            distortion: [0.0; 5],
        }
    }

    #[test]
    fn generated_scenes_are_deterministic_and_within_range() {
        let k = intrinsics();
        let a = Scene::generate(11, &k);
        let b = Scene::generate(11, &k);
        assert_eq!(a.planes, b.planes);
        let c = Scene::generate(12, &k);
        assert_ne!(a.planes, c.planes);
        assert!(a.planes.len() >= 2 + 4, "walls plus objects");
        for p in &a.planes[2..] {
            for corner in p.corners().unwrap() {
                assert!(corner[2] >= OBJECT_MIN_DEPTH_M - 1e-9);
                assert!(corner[2] <= OBJECT_MAX_DEPTH_M + 1e-9);
            }
            let n = p.normal;
            assert!((dot(n, n) - 1.0).abs() < 1e-12);
            assert!(dot(n, p.axis_u).abs() < 1e-12 && dot(n, p.axis_v).abs() < 1e-12);
        }
        let v = a.render_pinhole(&k);
        assert!(v.depth_m.iter().all(|&d| d > 0.4 && d <= 6.0 + 1e-3));
    }

    #[test]
    fn ray_cast_depth_is_exact_for_a_slanted_plane() {
        let p = Plane::oriented([0.1, -0.05, 2.0], 0.5, -0.3, Some([0.5, 0.5]), 0);
        let s = Scene {
            planes: vec![p.clone()],
            textures: vec![],
        };
        let dir = [0.03, -0.02, 1.0];
        let hit = s.cast([0.0; 3], dir).unwrap();
        // The hit point satisfies the plane equation n · (x − c) = 0 and lies on the ray.
        assert!(dot(p.normal, sub(hit.point_m, p.centre_m)).abs() < 1e-12);
        assert!((hit.point_m[0] / hit.point_m[2] - 0.03).abs() < 1e-12);
        assert!(
            (hit.t - hit.point_m[2]).abs() < 1e-12,
            "t is depth for dir.z = 1"
        );
        assert!(s.occluded([0.0; 3], [0.0, 0.0, 5.0]));
        assert!(!s.occluded([0.0; 3], [0.0, 0.0, 1.0]));
    }
}
