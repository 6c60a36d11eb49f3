//! Scenario files: a static background plus objects that move at configured speeds, for
//! measuring how fast depth follows a changing scene.
//!
//! A scenario is a TOML file (kebab-case keys, unknown keys refused):
//!
//! ```toml
//! description = "a 0.5 x 0.5 m textured box approaching from 3 m at 0.5 m/s"
//!
//! [background]
//! kind = "wall"            # "wall" (one textured fronto-parallel wall) or "procedural"
//! depth-m = 4.0            # the wall's distance
//! texture = "fractal"      # fractal | dead-leaves | stripes | checker | flat
//!
//! [[objects]]
//! name = "box"
//! size-m = [0.5, 0.5]      # width, height of its camera-facing side
//! texture = "dead-leaves"
//! start-m = [0.0, 0.0, 3.0]            # centre when its motion starts, webcam frame
//! velocity-m-per-s = [0.0, 0.0, -0.5]  # toward the camera
//! start-s = 1.0            # scene time the motion starts; before it the object waits
//! duration-s = 5.0         # it stops after this long (default: never)
//! repeat-every-s = 8.3     # the motion restarts this often (default: never)
//! start-jitter-s = 1.0     # each repetition starts up to this much later (seeded)
//!
//! [camera]                 # optional: the camera itself moves (a robot driving)
//! velocity-m-per-s = [0.0, 0.0, 0.3]   # forward, in the webcam frame at scene time 0
//! start-s = 0.0            # the same timing keys as an object's
//! duration-s = 4.0
//! ```
//!
//! Scene time is the frame's index on the camera's frame grid divided by its frame rate, so
//! a scenario plays identically whether the simulator paces frames in real time or not.
//! Objects are boxes seen face-on: a textured rectangle parallel to the image plane at the
//! box's centre depth. They are drawn over the static background (they must stay in front
//! of it, which loading checks) and are defocused by the same thin-lens model at the depth
//! they have at the frame's time.
//!
//! Camera ego-motion is a translation (no rotation) from the webcam frame's origin at scene
//! time 0; every object and the wall are seen where they stand relative to the camera at the
//! frame's time. It needs the `wall` background: the moving camera sees the wall as one more
//! layer composited per frame (a procedural scene would have to be rendered afresh every
//! frame), with a wall wide enough to fill the view over the whole motion. The simulated
//! Kinect sees the static background only, as it stands at scene time 0.

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;

use focusd_core::geometry::Intrinsics;

use crate::scene::{Plane, Scene};
use crate::texture::{Texture, TextureKind};

/// Nearest depth (m) a moving object's centre may reach.
pub const MIN_OBJECT_DEPTH_M: f64 = 0.1;

/// What stands still behind the moving objects (`[background]`, chosen by `kind`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case", tag = "kind")]
pub enum Background {
    /// One textured fronto-parallel wall filling the view.
    Wall {
        /// Its distance, metres.
        #[serde(rename = "depth-m")]
        depth_m: f64,
        /// Its texture.
        #[serde(default = "fractal")]
        texture: TextureKind,
    },
    /// The seeded procedural scene of [`crate::SceneKind::Planes`].
    Procedural,
}

/// An object that moves in a straight line at constant velocity (one `[[objects]]`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct MovingObject {
    /// Its name in messages.
    pub name: String,
    /// Width and height of its camera-facing side, metres.
    pub size_m: [f64; 2],
    /// Texture of that side.
    #[serde(default = "fractal")]
    pub texture: TextureKind,
    /// Centre when the motion starts, webcam frame, metres.
    pub start_m: [f64; 3],
    /// Velocity, webcam frame, metres per second.
    pub velocity_m_per_s: [f64; 3],
    /// Scene time the motion starts, seconds (within each repetition).
    #[serde(default)]
    pub start_s: f64,
    /// How long it moves, seconds; `None`: it does not move.
    pub duration_s: Option<f64>,
    /// The motion restarts every this many seconds; `None`: it runs once.
    pub repeat_every_s: Option<f64>,
    /// Each repetition's start is delayed by a seeded uniform draw in `[0, start_jitter_s]`.
    #[serde(default)]
    pub start_jitter_s: f64,
}

/// The camera's own translation (`[camera]`): from the webcam frame's origin at scene time
/// 0, with an object's timing keys.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct CameraMotion {
    /// Velocity in the webcam frame of scene time 0, metres per second (`+z`: forward).
    pub velocity_m_per_s: [f64; 3],
    /// Scene time the motion starts, seconds (within each repetition).
    #[serde(default)]
    pub start_s: f64,
    /// How long it moves, seconds.
    pub duration_s: Option<f64>,
    /// The motion restarts every this many seconds; `None`: it runs once.
    pub repeat_every_s: Option<f64>,
    /// Each repetition's start is delayed by a seeded uniform draw in `[0, start_jitter_s]`.
    #[serde(default)]
    pub start_jitter_s: f64,
}

/// A straight-line motion at constant velocity with its timing: an object's or the camera's.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Motion {
    start_m: [f64; 3],
    velocity_m_per_s: [f64; 3],
    start_s: f64,
    duration_s: Option<f64>,
    repeat_every_s: Option<f64>,
    start_jitter_s: f64,
    /// Mixed into the jitter's seed: one per object, another for the camera.
    salt: u64,
}

/// A scene with moving objects.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// What the file says it shows.
    pub description: String,
    /// The static part.
    pub background: Background,
    /// The moving part, drawn far to near at every frame.
    pub objects: Vec<MovingObject>,
    /// The camera's own motion; `None`: it stands still.
    pub camera: Option<CameraMotion>,
    /// Seed of the start jitter (the rig's seed).
    pub seed: u64,
}

/// The file: a scenario without the seed.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct File {
    #[serde(default)]
    description: String,
    background: Background,
    #[serde(default)]
    objects: Vec<MovingObject>,
    camera: Option<CameraMotion>,
}

fn fractal() -> TextureKind {
    TextureKind::Fractal
}

/// Why a scenario cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The file cannot be read.
    #[error("cannot read scenario {path}: {reason}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The reason (in the message, so not a separate source).
        reason: std::io::Error,
    },
    /// The file is not a valid scenario.
    #[error("scenario {path} is not valid TOML for a scenario: {reason}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message (it names the key and line).
        reason: String,
    },
    /// A value is out of range.
    #[error("scenario {path}: {what}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong and what is accepted.
        what: String,
    },
}

impl Scenario {
    /// Reads and checks a scenario file; `seed` draws the start jitter.
    ///
    /// # Errors
    /// [`ScenarioError`] naming the file and the bad key.
    pub fn load(path: &Path, seed: u64) -> Result<Self, ScenarioError> {
        let text = std::fs::read_to_string(path).map_err(|reason| ScenarioError::Read {
            path: path.to_owned(),
            reason,
        })?;
        Self::parse(&text, seed).map_err(|e| match e {
            ScenarioError::Parse { reason, .. } => ScenarioError::Parse {
                path: path.to_owned(),
                reason,
            },
            ScenarioError::Invalid { what, .. } => ScenarioError::Invalid {
                path: path.to_owned(),
                what,
            },
            other @ ScenarioError::Read { .. } => other,
        })
    }

    /// Parses and checks scenario text (errors name the path `<text>`).
    ///
    /// # Errors
    /// [`ScenarioError::Parse`] or [`ScenarioError::Invalid`].
    pub fn parse(text: &str, seed: u64) -> Result<Self, ScenarioError> {
        let path = PathBuf::from("<text>");
        let file: File = toml::from_str(text).map_err(|e| ScenarioError::Parse {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        let s = Self {
            description: file.description,
            background: file.background,
            objects: file.objects,
            camera: file.camera,
            seed,
        };
        s.validate()
            .map_err(|what| ScenarioError::Invalid { path, what })?;
        Ok(s)
    }

    fn validate(&self) -> Result<(), String> {
        let wall = match self.background {
            Background::Wall { depth_m, .. } => {
                if !(depth_m.is_finite() && (0.2..=100.0).contains(&depth_m)) {
                    return Err(format!(
                        "background depth-m is {depth_m}; use 0.2–100 metres"
                    ));
                }
                Some(depth_m)
            }
            Background::Procedural => None,
        };
        if let Some(c) = &self.camera {
            c.motion().validate("[camera]")?;
            let Some(w) = wall else {
                return Err(
                    "[camera] moves the camera, which needs [background] kind = \"wall\" \
                            (a procedural scene cannot be re-rendered every frame)"
                        .to_owned(),
                );
            };
            let near = w - self.forward_travel_m();
            if near < 0.2 {
                return Err(format!(
                    "[camera] comes to {near:.3} m of the background wall; keep at least \
                     0.2 m (shorten duration-s)"
                ));
            }
        }
        for (index, o) in self.objects.iter().enumerate() {
            o.validate(index)?;
            let n = &o.name;
            let (z0, z1) = (o.start_m[2], o.end_m()[2]);
            // The object's nearest and the camera's farthest forward may not fall together:
            // the check assumes they do.
            let near = z0.min(z1) - self.forward_travel_m();
            if near < MIN_OBJECT_DEPTH_M {
                return Err(format!(
                    "object `{n}` comes to {near:.3} m of the camera; keep its centre at least \
                     {MIN_OBJECT_DEPTH_M} m from it (shorten duration-s)"
                ));
            }
            if let Some(w) = wall {
                let far = z0.max(z1);
                if far >= w {
                    return Err(format!(
                        "object `{n}` reaches {far:.3} m, not in front of the background wall \
                         at {w} m; moving objects are drawn over the background"
                    ));
                }
            }
        }
        Ok(())
    }

    /// How far forward (`+z`) the camera gets from where it starts, metres (0 when it stands
    /// still or backs away).
    fn forward_travel_m(&self) -> f64 {
        self.camera.as_ref().map_or(0.0, |c| c.reach_m().1[2])
    }

    /// The camera's position at scene time `t_s`, webcam frame of scene time 0, metres.
    #[must_use]
    pub fn camera_at_m(&self, t_s: f64) -> [f64; 3] {
        self.camera
            .as_ref()
            .map_or([0.0; 3], |c| c.position_at_m(self.seed, t_s))
    }

    /// Where the camera sees object `index`'s centre at scene time `t_s`: relative to the
    /// camera then, metres.
    ///
    /// # Panics
    /// When there is no object `index`.
    #[must_use]
    pub fn relative_centre_m(&self, index: usize, t_s: f64) -> [f64; 3] {
        let c = self.objects[index].centre_at_m(self.seed, index, t_s);
        let p = self.camera_at_m(t_s);
        [c[0] - p[0], c[1] - p[1], c[2] - p[2]]
    }

    /// Every scene time before `until_s` at which object `index`'s centre comes down through
    /// `depth_m` from the camera (the moments it crosses it, approaching or approached),
    /// ascending. A still camera's are [`MovingObject::crossings_s`]'; with a moving camera
    /// they are found on a 1 ms grid and refined by bisection (to well under a microsecond).
    ///
    /// # Panics
    /// When there is no object `index`.
    #[must_use]
    pub fn crossings_s(&self, index: usize, depth_m: f64, until_s: f64) -> Vec<f64> {
        if self.camera.is_none() {
            return self.objects[index].crossings_s(self.seed, index, depth_m, until_s);
        }
        let z = |t: f64| self.relative_centre_m(index, t)[2];
        let dt = 1e-3;
        let mut out = Vec::new();
        let (mut t0, mut z0) = (0.0, z(0.0));
        while t0 < until_s {
            let t1 = (t0 + dt).min(until_s);
            let z1 = z(t1);
            if z0 > depth_m && z1 <= depth_m {
                let (mut lo, mut hi) = (t0, t1);
                for _ in 0..40 {
                    let mid = 0.5 * (lo + hi);
                    if z(mid) > depth_m {
                        lo = mid;
                    } else {
                        hi = mid;
                    }
                }
                out.push(hi);
            }
            (t0, z0) = (t1, z1);
        }
        out
    }

    /// The background wall's depth from the camera at scene time `t_s`, metres; `None` for
    /// the procedural background.
    #[must_use]
    pub fn wall_depth_m(&self, t_s: f64) -> Option<f64> {
        match self.background {
            Background::Wall { depth_m, .. } => Some(depth_m - self.camera_at_m(t_s)[2]),
            Background::Procedural => None,
        }
    }

    /// How often the scenario's motion repeats, seconds: the first object's, else the
    /// camera's.
    #[must_use]
    pub fn repeat_every_s(&self) -> Option<f64> {
        self.objects
            .first()
            .and_then(|o| o.repeat_every_s)
            .or_else(|| self.camera.as_ref().and_then(|c| c.repeat_every_s))
    }

    /// The background wall as a moving camera sees it at scene time `t_s`: its centre
    /// relative to the camera and its side (a square), metres; `None` when the camera stands
    /// still (the wall is then the cached static scene) or there is no wall.
    #[must_use]
    pub fn moving_wall_m(&self, k: &Intrinsics, t_s: f64) -> Option<([f64; 3], f64)> {
        let Background::Wall { depth_m, .. } = self.background else {
            return None;
        };
        self.camera.as_ref()?;
        let p = self.camera_at_m(t_s);
        Some(([-p[0], -p[1], depth_m - p[2]], self.wall_span_m(k, depth_m)))
    }

    /// The side of the square wall, metres: 1.4 view widths at its distance, or wide enough
    /// to fill the view wherever a moving camera takes it (1.2 times what that needs).
    fn wall_span_m(&self, k: &Intrinsics, depth_m: f64) -> f64 {
        let still = 1.4 * depth_m * f64::from(k.width) / 2.0 / k.fx;
        let Some(c) = &self.camera else {
            return still;
        };
        let (lo, hi) = c.reach_m();
        // Farthest from the wall when backed away the most.
        let far_m = depth_m - lo[2];
        let half = |lateral: f64, centre: f64, size: u32, f: f64| {
            lateral + far_m * centre.max(f64::from(size) - centre) / f
        };
        let hx = half(lo[0].abs().max(hi[0]), k.cx, k.width, k.fx);
        let hy = half(lo[1].abs().max(hi[1]), k.cy, k.height, k.fy);
        still.max(2.4 * hx.max(hy))
    }

    /// The static scene behind the objects, laid out for the view of `k`.
    #[must_use]
    pub fn static_scene(&self, k: &Intrinsics) -> Scene {
        match self.background {
            Background::Procedural => Scene::generate(self.seed, k),
            Background::Wall { depth_m, texture } => {
                let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ 0x0000_3a11_5eed);
                let span_m = self.wall_span_m(k, depth_m);
                let n = texels_for(k, span_m, depth_m - self.forward_travel_m());
                let tex = Texture::generate(texture, n, n, true, &mut rng);
                let mut wall = Plane::oriented([0.0, 0.0, depth_m], 0.0, 0.0, None, 0);
                wall.texture_span_m = [span_m, span_m];
                Scene {
                    planes: vec![wall],
                    textures: vec![tex],
                }
            }
        }
    }

    /// One texture per object, seeded, about 1.3 texels per pixel at its nearest.
    #[must_use]
    pub fn object_textures(&self, k: &Intrinsics) -> Vec<Texture> {
        self.objects
            .iter()
            .enumerate()
            .map(|(i, o)| {
                let mut rng =
                    ChaCha8Rng::seed_from_u64(self.seed ^ 0x0b1e_c7e8 ^ ((i as u64) << 32));
                let near = o.start_m[2].min(o.end_m()[2]) - self.forward_travel_m();
                let tw = texels_for(k, o.size_m[0], near);
                let th = texels_for(k, o.size_m[1], near);
                Texture::generate(o.texture, tw, th, false, &mut rng)
            })
            .collect()
    }

    /// The nearest depth, metres, any object's centre reaches from the camera (and a moving
    /// camera's wall).
    #[must_use]
    pub fn nearest_object_depth_m(&self) -> Option<f64> {
        let forward = self.forward_travel_m();
        let wall = match (&self.camera, &self.background) {
            (Some(_), Background::Wall { depth_m, .. }) => Some(depth_m - forward),
            _ => None,
        };
        self.objects
            .iter()
            .map(|o| o.start_m[2].min(o.end_m()[2]) - forward)
            .chain(wall)
            .reduce(f64::min)
    }
}

fn texels_for(k: &Intrinsics, span_m: f64, depth_m: f64) -> usize {
    ((1.3 * k.fx * span_m / depth_m).ceil() as usize).clamp(16, 1024)
}

fn finite_all(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

impl MovingObject {
    fn motion(&self, index: usize) -> Motion {
        Motion {
            start_m: self.start_m,
            velocity_m_per_s: self.velocity_m_per_s,
            start_s: self.start_s,
            duration_s: self.duration_s,
            repeat_every_s: self.repeat_every_s,
            start_jitter_s: self.start_jitter_s,
            salt: (index as u64) << 40,
        }
    }

    fn validate(&self, index: usize) -> Result<(), String> {
        let n = &self.name;
        if !(finite_all(&self.size_m) && self.size_m.iter().all(|&s| s > 0.0 && s <= 50.0)) {
            return Err(format!(
                "object `{n}`: size-m {:?} needs two sizes in (0, 50] metres",
                self.size_m
            ));
        }
        if !finite_all(&self.start_m) {
            return Err(format!("object `{n}`: start-m must be finite"));
        }
        self.motion(index).validate(&format!("object `{n}`"))
    }

    /// Where the motion ends (its centre after `duration_s`).
    #[must_use]
    pub fn end_m(&self) -> [f64; 3] {
        self.motion(0).end_m()
    }

    /// The scene time, seconds, repetition `k` starts moving (`index`: its place in the
    /// scenario, which seeds its jitter).
    #[must_use]
    pub fn motion_start_s(&self, seed: u64, index: usize, k: u64) -> f64 {
        self.motion(index).start_of(seed, k)
    }

    /// The centre, webcam frame of scene time 0, metres, at scene time `t_s` (where it
    /// stands; [`Scenario::relative_centre_m`] gives where a moving camera sees it).
    #[must_use]
    pub fn centre_at_m(&self, seed: u64, index: usize, t_s: f64) -> [f64; 3] {
        self.motion(index).at_m(seed, t_s)
    }

    /// Every scene time before `until_s` at which the centre's depth comes down through
    /// `depth_m` (the moments an approaching object crosses it), ascending; a still camera's
    /// view.
    #[must_use]
    pub fn crossings_s(&self, seed: u64, index: usize, depth_m: f64, until_s: f64) -> Vec<f64> {
        let m = self.motion(index);
        let vz = m.velocity_m_per_s[2];
        let duration = m.duration_s.unwrap_or(0.0);
        if vz >= 0.0 || m.start_m[2] <= depth_m {
            return Vec::new();
        }
        let tau = (m.start_m[2] - depth_m) / -vz;
        if tau > duration {
            return Vec::new();
        }
        let mut out = Vec::new();
        for k in 0.. {
            let t = m.start_of(seed, k) + tau;
            if t >= until_s {
                break;
            }
            out.push(t);
            if m.repeat_every_s.is_none() {
                break;
            }
        }
        out
    }
}

impl CameraMotion {
    /// Mixed into the jitter's seed (no object's index reaches it).
    const SALT: u64 = 0xffff_ff00_0000_0000;

    fn motion(&self) -> Motion {
        Motion {
            start_m: [0.0; 3],
            velocity_m_per_s: self.velocity_m_per_s,
            start_s: self.start_s,
            duration_s: self.duration_s,
            repeat_every_s: self.repeat_every_s,
            start_jitter_s: self.start_jitter_s,
            salt: Self::SALT,
        }
    }

    /// The camera's position, webcam frame of scene time 0, metres, at scene time `t_s`.
    #[must_use]
    pub fn position_at_m(&self, seed: u64, t_s: f64) -> [f64; 3] {
        self.motion().at_m(seed, t_s)
    }

    /// The farthest it travels along each axis, both ways: `([min x, y, z], [max x, y, z])`
    /// (the motion is a segment from the origin, repeated).
    fn reach_m(&self) -> ([f64; 3], [f64; 3]) {
        let end = self.motion().end_m();
        (end.map(|v| v.min(0.0)), end.map(|v| v.max(0.0)))
    }
}

impl Motion {
    fn validate(&self, who: &str) -> Result<(), String> {
        if !finite_all(&self.velocity_m_per_s) {
            return Err(format!("{who}: velocity-m-per-s must be finite"));
        }
        for (key, v) in [
            ("start-s", self.start_s),
            ("start-jitter-s", self.start_jitter_s),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("{who}: {key} is {v}; use seconds ≥ 0"));
            }
        }
        if let Some(d) = self.duration_s {
            if !(d.is_finite() && d >= 0.0) {
                return Err(format!("{who}: duration-s is {d}; use seconds ≥ 0"));
            }
        }
        if self.duration_s.is_none() && self.velocity_m_per_s.iter().any(|&v| v != 0.0) {
            return Err(format!(
                "{who} moves but has no duration-s; give how long it moves"
            ));
        }
        if let Some(r) = self.repeat_every_s {
            let busy = self.start_s + self.start_jitter_s + self.duration_s.unwrap_or(f64::NAN);
            if !(r.is_finite() && r > 0.0 && busy <= r) {
                return Err(format!(
                    "{who}: repeat-every-s is {r}, but each repetition needs start-s + \
                     start-jitter-s + duration-s = {busy} s; set duration-s and a repeat-every-s \
                     at least that long"
                ));
            }
        }
        Ok(())
    }

    /// Where the motion ends (after `duration_s`).
    fn end_m(&self) -> [f64; 3] {
        self.moved_for(self.duration_s.unwrap_or(0.0))
    }

    /// The position after moving for `tau_s` seconds from `start_m`.
    fn moved_for(&self, tau_s: f64) -> [f64; 3] {
        let (p, v) = (self.start_m, self.velocity_m_per_s);
        [
            p[0] + v[0] * tau_s,
            p[1] + v[1] * tau_s,
            p[2] + v[2] * tau_s,
        ]
    }

    /// The delay of repetition `k` (seeded by `seed`, the salt and `k`).
    fn jitter_s(&self, seed: u64, k: u64) -> f64 {
        if self.start_jitter_s <= 0.0 {
            return 0.0;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0b1e_c700_0000_0000 ^ self.salt ^ k);
        rng.gen_range(0.0..=self.start_jitter_s)
    }

    /// The scene time, seconds, repetition `k` starts moving.
    fn start_of(&self, seed: u64, k: u64) -> f64 {
        let base = self.repeat_every_s.map_or(0.0, |r| r * k as f64);
        base + self.start_s + self.jitter_s(seed, k)
    }

    /// The position at scene time `t_s`.
    fn at_m(&self, seed: u64, t_s: f64) -> [f64; 3] {
        let k = match self.repeat_every_s {
            Some(r) if t_s > 0.0 => (t_s / r).floor() as u64,
            _ => 0,
        };
        let tau = (t_s - self.start_of(seed, k)).clamp(0.0, self.duration_s.unwrap_or(0.0));
        self.moved_for(tau)
    }
}

#[cfg(test)]
#[expect(
    clippy::float_cmp,
    reason = "positions before the motion starts are the start exactly"
)]
mod tests {
    use super::*;

    const APPROACH: &str = r#"
description = "a box approaching"
[background]
kind = "wall"
depth-m = 4.0
[[objects]]
name = "box"
size-m = [0.5, 0.5]
texture = "dead-leaves"
start-m = [0.0, 0.0, 3.0]
velocity-m-per-s = [0.0, 0.0, -0.5]
start-s = 1.0
duration-s = 5.0
repeat-every-s = 8.0
start-jitter-s = 1.5
"#;

    #[test]
    fn an_approaching_box_moves_at_its_speed_and_repeats_with_seeded_jitter() {
        let s = Scenario::parse(APPROACH, 3).unwrap();
        let o = &s.objects[0];
        assert_eq!(o.texture, TextureKind::DeadLeaves);
        let t0 = o.motion_start_s(3, 0, 0);
        assert!((1.0..=2.5).contains(&t0), "{t0}");
        assert_eq!(
            o.centre_at_m(3, 0, 0.5),
            [0.0, 0.0, 3.0],
            "waits before start-s"
        );
        let z = |t: f64| o.centre_at_m(3, 0, t)[2];
        assert!((z(t0 + 2.0) - 2.0).abs() < 1e-9, "0.5 m/s for 2 s");
        assert!((z(t0 + 5.5) - 0.5).abs() < 1e-9, "stops after duration-s");
        // The second repetition restarts at 3 m, delayed by its own draw.
        assert!((z(8.0 + 0.5) - 3.0).abs() < 1e-9);
        let t1 = o.motion_start_s(3, 0, 1) - 8.0;
        assert!(
            (1.0..=2.5).contains(&t1) && (t1 - (t0)).abs() > 1e-6,
            "{t0} {t1}"
        );
        // Crossings of 1.0 m: 4 s after each start.
        let c = o.crossings_s(3, 0, 1.0, 24.0);
        assert_eq!(c.len(), 3);
        for (k, t) in c.iter().enumerate() {
            assert!((z(*t) - 1.0).abs() < 1e-9, "{k}: {}", z(*t));
            assert!((z(*t - 0.1) - 1.05).abs() < 1e-9);
        }
        // Another seed moves the starts.
        let other = Scenario::parse(APPROACH, 4).unwrap();
        assert_ne!(other.objects[0].motion_start_s(4, 0, 0), t0);
        assert_eq!(s.nearest_object_depth_m(), Some(0.5));
    }

    #[test]
    fn every_shipped_scenario_loads() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            let s = Scenario::load(&path, 0).unwrap_or_else(|e| panic!("{e}"));
            assert!(
                !s.description.is_empty(),
                "{} says what it shows",
                path.display()
            );
            n += 1;
        }
        assert!(n >= 1, "no scenario in {}", dir.display());
    }

    #[test]
    fn bad_scenarios_name_the_key_and_the_fix() {
        let cases = [
            (
                APPROACH.replace("depth-m = 4.0", "depth-m = 2.0"),
                "not in front",
            ),
            (
                APPROACH.replace(
                    "duration-s = 5.0\nrepeat-every-s = 8.0",
                    "duration-s = 7.0\nrepeat-every-s = 10.0",
                ),
                "comes to",
            ),
            (
                APPROACH.replace("repeat-every-s = 8.0", "repeat-every-s = 6.0"),
                "repeat-every-s",
            ),
            (APPROACH.replace("duration-s = 5.0\n", ""), "no duration-s"),
            (APPROACH.replace("size-m", "sise-m"), "sise-m"),
            (APPROACH.replace("\"wall\"", "\"floor\""), "floor"),
            (APPROACH.replace("dead-leaves", "plaid"), "plaid"),
            (
                APPROACH.replace("size-m = [0.5, 0.5]", "size-m = [0.5, -1.0]"),
                "size-m",
            ),
        ];
        for (text, needle) in cases {
            let e = Scenario::parse(&text, 0).unwrap_err().to_string();
            assert!(e.contains(needle), "{needle}: {e}");
        }
        let camera = |motion: &str| format!("{APPROACH}\n[camera]\n{motion}\n");
        let cases = [
            (
                camera("velocity-m-per-s = [0.0, 0.0, 0.5]\nduration-s = 2.0")
                    .replace("\"wall\"", "\"procedural\"")
                    .replace("depth-m = 4.0\n", ""),
                "needs [background] kind = \"wall\"",
            ),
            (
                camera("velocity-m-per-s = [0.0, 0.0, 0.5]"),
                "[camera] moves but has no duration-s",
            ),
            (
                camera("velocity-m-per-s = [0.0, 0.0, 1.0]\nduration-s = 3.9"),
                "of the background wall",
            ),
            // The box comes to 0.5 m; a camera 0.45 m forward leaves 0.05 m.
            (
                camera("velocity-m-per-s = [0.0, 0.0, 0.5]\nduration-s = 0.9"),
                "comes to 0.050 m of the camera",
            ),
            (
                camera("velocity-m-per-s = [0.0, 0.0, 0.1]\nduration-s = 1.0\nyaw-deg = 3.0"),
                "yaw-deg",
            ),
        ];
        for (text, needle) in cases {
            let e = Scenario::parse(&text, 0).unwrap_err().to_string();
            assert!(e.contains(needle), "{needle}: {e}");
        }
        let ok = Scenario::parse(
            &camera("velocity-m-per-s = [0.1, 0.0, 0.3]\nduration-s = 1.0"),
            0,
        );
        let ok = ok.unwrap();
        assert!((ok.camera_at_m(5.0)[2] - 0.3).abs() < 1e-12);
        assert!((ok.wall_depth_m(5.0).unwrap() - 3.7).abs() < 1e-12);
        // The box at 0.5 m/s; the camera 0.3 m forward in its first second, then still: every
        // approach crosses 1.0 m from the camera 0.6 s earlier than a still camera sees it.
        let still = Scenario::parse(APPROACH, 0).unwrap();
        let (a, b) = (
            still.crossings_s(0, 1.0, 24.0),
            ok.crossings_s(0, 1.0, 24.0),
        );
        assert_eq!((a.len(), b.len()), (3, 3), "{a:?} {b:?}");
        for (a, b) in a.iter().zip(&b) {
            assert!((a - b - 0.6).abs() < 1e-6, "{a} {b}");
            assert!((ok.relative_centre_m(0, *b)[2] - 1.0).abs() < 1e-6);
        }
        assert!((ok.relative_centre_m(0, 0.5)[0] + 0.05).abs() < 1e-12);
        let e = Scenario::load(Path::new("/nonexistent/approach.toml"), 0).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/approach.toml"), "{e}");
    }
}
