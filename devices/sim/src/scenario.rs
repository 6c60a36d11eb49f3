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
//! ```
//!
//! Scene time is the frame's index on the camera's frame grid divided by its frame rate, so
//! a scenario plays identically whether the simulator paces frames in real time or not.
//! Objects are boxes seen face-on: a textured rectangle parallel to the image plane at the
//! box's centre depth. They are drawn over the static background (they must stay in front
//! of it, which loading checks) and are defocused by the same thin-lens model at the depth
//! they have at the frame's time. The simulated Kinect sees the static background only.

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

/// A scene with moving objects.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// What the file says it shows.
    pub description: String,
    /// The static part.
    pub background: Background,
    /// The moving part, drawn far to near at every frame.
    pub objects: Vec<MovingObject>,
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
        for o in &self.objects {
            o.validate(wall)?;
        }
        Ok(())
    }

    /// The static scene behind the objects, laid out for the view of `k`.
    #[must_use]
    pub fn static_scene(&self, k: &Intrinsics) -> Scene {
        match self.background {
            Background::Procedural => Scene::generate(self.seed, k),
            Background::Wall { depth_m, texture } => {
                let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ 0x0000_3a11_5eed);
                let span_m = 1.4 * depth_m * f64::from(k.width) / 2.0 / k.fx;
                let n = texels_for(k, span_m, depth_m);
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
                let near = o.start_m[2].min(o.end_m()[2]);
                let tw = texels_for(k, o.size_m[0], near);
                let th = texels_for(k, o.size_m[1], near);
                Texture::generate(o.texture, tw, th, false, &mut rng)
            })
            .collect()
    }

    /// The nearest depth, metres, any object's centre reaches.
    #[must_use]
    pub fn nearest_object_depth_m(&self) -> Option<f64> {
        self.objects
            .iter()
            .map(|o| o.start_m[2].min(o.end_m()[2]))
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
    fn validate(&self, wall_m: Option<f64>) -> Result<(), String> {
        let n = &self.name;
        if !(finite_all(&self.size_m) && self.size_m.iter().all(|&s| s > 0.0 && s <= 50.0)) {
            return Err(format!(
                "object `{n}`: size-m {:?} needs two sizes in (0, 50] metres",
                self.size_m
            ));
        }
        if !(finite_all(&self.start_m) && finite_all(&self.velocity_m_per_s)) {
            return Err(format!(
                "object `{n}`: start-m and velocity-m-per-s must be finite"
            ));
        }
        for (key, v) in [
            ("start-s", self.start_s),
            ("start-jitter-s", self.start_jitter_s),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("object `{n}`: {key} is {v}; use seconds ≥ 0"));
            }
        }
        if let Some(d) = self.duration_s {
            if !(d.is_finite() && d >= 0.0) {
                return Err(format!("object `{n}`: duration-s is {d}; use seconds ≥ 0"));
            }
        }
        if self.duration_s.is_none() && self.velocity_m_per_s.iter().any(|&v| v != 0.0) {
            return Err(format!(
                "object `{n}` moves but has no duration-s; give how long it moves"
            ));
        }
        if let Some(r) = self.repeat_every_s {
            let busy = self.start_s + self.start_jitter_s + self.duration_s.unwrap_or(f64::NAN);
            if !(r.is_finite() && r > 0.0 && busy <= r) {
                return Err(format!(
                    "object `{n}`: repeat-every-s is {r}, but each repetition needs start-s + \
                     start-jitter-s + duration-s = {busy} s; set duration-s and a repeat-every-s \
                     at least that long"
                ));
            }
        }
        let (z0, z1) = (self.start_m[2], self.end_m()[2]);
        let near = z0.min(z1);
        if near < MIN_OBJECT_DEPTH_M {
            return Err(format!(
                "object `{n}` comes to {near:.3} m; keep its centre at least \
                 {MIN_OBJECT_DEPTH_M} m from the camera (shorten duration-s)"
            ));
        }
        if let Some(w) = wall_m {
            let far = z0.max(z1);
            if far >= w {
                return Err(format!(
                    "object `{n}` reaches {far:.3} m, not in front of the background wall at \
                     {w} m; moving objects are drawn over the background"
                ));
            }
        }
        Ok(())
    }

    /// Where the motion ends (its centre after `duration_s`).
    #[must_use]
    pub fn end_m(&self) -> [f64; 3] {
        self.moved_for(self.duration_s.unwrap_or(0.0))
    }

    /// The centre after moving for `tau_s` seconds from `start_m`.
    fn moved_for(&self, tau_s: f64) -> [f64; 3] {
        let (p, v) = (self.start_m, self.velocity_m_per_s);
        [
            p[0] + v[0] * tau_s,
            p[1] + v[1] * tau_s,
            p[2] + v[2] * tau_s,
        ]
    }

    /// The delay of repetition `k` (seeded by `seed`, the object's index and `k`).
    fn jitter_s(&self, seed: u64, index: usize, k: u64) -> f64 {
        if self.start_jitter_s <= 0.0 {
            return 0.0;
        }
        let mut rng =
            ChaCha8Rng::seed_from_u64(seed ^ 0x0b1e_c700_0000_0000 ^ ((index as u64) << 40) ^ k);
        rng.gen_range(0.0..=self.start_jitter_s)
    }

    /// The scene time, seconds, repetition `k` starts moving.
    #[must_use]
    pub fn motion_start_s(&self, seed: u64, index: usize, k: u64) -> f64 {
        let base = self.repeat_every_s.map_or(0.0, |r| r * k as f64);
        base + self.start_s + self.jitter_s(seed, index, k)
    }

    /// The centre, webcam frame, metres, at scene time `t_s`.
    #[must_use]
    pub fn centre_at_m(&self, seed: u64, index: usize, t_s: f64) -> [f64; 3] {
        let k = match self.repeat_every_s {
            Some(r) if t_s > 0.0 => (t_s / r).floor() as u64,
            _ => 0,
        };
        let tau =
            (t_s - self.motion_start_s(seed, index, k)).clamp(0.0, self.duration_s.unwrap_or(0.0));
        self.moved_for(tau)
    }

    /// Every scene time before `until_s` at which the centre's depth comes down through
    /// `depth_m` (the moments an approaching object crosses it), ascending.
    #[must_use]
    pub fn crossings_s(&self, seed: u64, index: usize, depth_m: f64, until_s: f64) -> Vec<f64> {
        let vz = self.velocity_m_per_s[2];
        let duration = self.duration_s.unwrap_or(0.0);
        if vz >= 0.0 || self.start_m[2] <= depth_m {
            return Vec::new();
        }
        let tau = (self.start_m[2] - depth_m) / -vz;
        if tau > duration {
            return Vec::new();
        }
        let mut out = Vec::new();
        for k in 0.. {
            let t = self.motion_start_s(seed, index, k) + tau;
            if t >= until_s {
                break;
            }
            out.push(t);
            if self.repeat_every_s.is_none() {
                break;
            }
        }
        out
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
        let e = Scenario::load(Path::new("/nonexistent/approach.toml"), 0).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/approach.toml"), "{e}");
    }
}
