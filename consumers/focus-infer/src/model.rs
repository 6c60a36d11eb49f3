//! What an exported network says about itself (the `focusd.*` metadata `focusd_training
//! export` writes, and its input and output shapes), and the check of a stream against it.
//! Free of ONNX Runtime: parsed from plain strings and shapes, unit-tested without a model.

use std::collections::BTreeMap;

/// Which slices of a stack the model takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SliceSelection {
    /// Every slice, in sweep order.
    All,
    /// The last slice alone (the report's single-image experiment).
    Last,
}

/// How many slices the model takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Slices {
    /// Any number (`focus-volume`): the in-focus distances are an input.
    Any,
    /// Exactly this many.
    Fixed(usize),
}

/// An exported model's facts.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelFacts {
    /// `focusd.model_id`: names the model in every depth message.
    pub model_id: String,
    /// `focusd.model`: `paper`, `paper-single` or `focus-volume`.
    pub model: String,
    /// `focusd.slices`.
    pub slices: Slices,
    /// `focusd.slice_selection`.
    pub selection: SliceSelection,
    /// Input width and height, pixels.
    pub input: (usize, usize),
    /// Output width and height.
    pub output: (usize, usize),
    /// The in-focus distances it was trained on (`None` = infinity).
    pub trained_focus_distances_m: Vec<Option<f64>>,
    /// Whether the graph takes `focus_distances_m` (the paper networks do not).
    pub takes_distances: bool,
    /// Whether it gives `confidence`.
    pub gives_confidence: bool,
}

/// Why a model cannot be used, or does not fit the stream.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ModelError {
    /// A metadata key is missing.
    #[error(
        "the model has no metadata {key:?}: it was not exported by `python -m focusd_training \
         export` (which writes the focusd.* keys focus-infer needs); export it again"
    )]
    MissingMetadata {
        /// The key.
        key: &'static str,
    },
    /// A metadata value cannot be parsed.
    #[error("the model's metadata {key:?} is {value:?}: {why}")]
    BadMetadata {
        /// The key.
        key: &'static str,
        /// Its value.
        value: String,
        /// What was expected.
        why: &'static str,
    },
    /// A graph input or output does not have the shape the metadata promises.
    #[error("the model's {what} is {got}; its metadata says {want}: export it again")]
    Shape {
        /// Which input or output.
        what: String,
        /// What the graph has.
        got: String,
        /// What the metadata implies.
        want: String,
    },
    /// The stream does not fit the model.
    #[error("the model {model_id} takes {model_side}, the stream has {stream_side}: {fix}")]
    Mismatch {
        /// The model.
        model_id: String,
        /// What the model takes.
        model_side: String,
        /// What the stream has.
        stream_side: String,
        /// What to do.
        fix: &'static str,
    },
}

/// A graph input or output: name and shape (-1 = dynamic).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Port {
    /// Its name.
    pub name: String,
    /// Its shape.
    pub shape: Vec<i64>,
}

fn key<'a>(meta: &'a BTreeMap<String, String>, k: &'static str) -> Result<&'a str, ModelError> {
    meta.get(k)
        .map(String::as_str)
        .ok_or(ModelError::MissingMetadata { key: k })
}

fn size(meta: &BTreeMap<String, String>, k: &'static str) -> Result<(usize, usize), ModelError> {
    let v = key(meta, k)?;
    let bad = || ModelError::BadMetadata {
        key: k,
        value: v.to_owned(),
        why: "expected WIDTHxHEIGHT",
    };
    let (w, h) = v.split_once('x').ok_or_else(bad)?;
    let w: usize = w.parse().map_err(|_| bad())?;
    let h: usize = h.parse().map_err(|_| bad())?;
    if w == 0 || h == 0 {
        return Err(bad());
    }
    Ok((w, h))
}

fn shape_text(s: &[i64]) -> String {
    let dims: Vec<String> = s
        .iter()
        .map(|&d| if d < 0 { "?".to_owned() } else { d.to_string() })
        .collect();
    format!("[{}]", dims.join(", "))
}

/// Whether `got` fits `want` (`None` in `want`: any; -1 in `got`: dynamic, fits anything).
fn fits(got: &[i64], want: &[Option<i64>]) -> bool {
    got.len() == want.len()
        && got
            .iter()
            .zip(want)
            .all(|(&g, w)| w.is_none_or(|w| g < 0 || g == w))
}

fn want_text(want: &[Option<i64>]) -> String {
    shape_text(&want.iter().map(|w| w.unwrap_or(-1)).collect::<Vec<_>>())
}

impl ModelFacts {
    /// Parses the metadata and checks the graph's inputs and outputs against it.
    ///
    /// # Errors
    /// [`ModelError`] naming the key, input or output.
    pub fn parse(
        meta: &BTreeMap<String, String>,
        inputs: &[Port],
        outputs: &[Port],
    ) -> Result<Self, ModelError> {
        let model_id = key(meta, "focusd.model_id")?.to_owned();
        let model = key(meta, "focusd.model")?.to_owned();
        let slices = match key(meta, "focusd.slices")? {
            "any" => Slices::Any,
            v => Slices::Fixed(v.parse().ok().filter(|&n| n > 0).ok_or_else(|| {
                ModelError::BadMetadata {
                    key: "focusd.slices",
                    value: v.to_owned(),
                    why: "expected \"any\" or a positive count",
                }
            })?),
        };
        let selection = match key(meta, "focusd.slice_selection")? {
            "all" => SliceSelection::All,
            "last" => SliceSelection::Last,
            v => {
                return Err(ModelError::BadMetadata {
                    key: "focusd.slice_selection",
                    value: v.to_owned(),
                    why: "expected \"all\" or \"last\"",
                })
            }
        };
        let input = size(meta, "focusd.input_size")?;
        let output = size(meta, "focusd.output_size")?;
        let dist_text = key(meta, "focusd.trained_focus_distances_m")?;
        let trained_focus_distances_m: Vec<Option<f64>> =
            serde_json::from_str(dist_text).map_err(|_| ModelError::BadMetadata {
                key: "focusd.trained_focus_distances_m",
                value: dist_text.to_owned(),
                why: "expected a JSON list of metres (null = infinity)",
            })?;
        let find = |ports: &[Port], name: &str| ports.iter().find(|p| p.name == name).cloned();
        let stack = find(inputs, "stack").ok_or_else(|| ModelError::Shape {
            what: "input list".into(),
            got: names(inputs),
            want: "an input named \"stack\"".into(),
        })?;
        let n = match slices {
            Slices::Any => None,
            Slices::Fixed(n) => Some(i64::try_from(n).unwrap_or(i64::MAX)),
        };
        let (w, h) = (
            i64::try_from(input.0).unwrap_or(i64::MAX),
            i64::try_from(input.1).unwrap_or(i64::MAX),
        );
        let want = [None, n, Some(3), Some(h), Some(w)];
        if !fits(&stack.shape, &want) {
            return Err(ModelError::Shape {
                what: "input \"stack\"".into(),
                got: shape_text(&stack.shape),
                want: want_text(&want),
            });
        }
        let (ow, oh) = (
            i64::try_from(output.0).unwrap_or(i64::MAX),
            i64::try_from(output.1).unwrap_or(i64::MAX),
        );
        find(outputs, "depth_m").ok_or_else(|| ModelError::Shape {
            what: "output list".into(),
            got: names(outputs),
            want: "an output named \"depth_m\"".into(),
        })?;
        let want_out = [None, Some(oh), Some(ow)];
        for p in outputs
            .iter()
            .filter(|p| p.name == "depth_m" || p.name == "confidence")
        {
            if !fits(&p.shape, &want_out) {
                return Err(ModelError::Shape {
                    what: format!("output {:?}", p.name),
                    got: shape_text(&p.shape),
                    want: want_text(&want_out),
                });
            }
        }
        Ok(Self {
            model_id,
            model,
            slices,
            selection,
            input,
            output,
            trained_focus_distances_m,
            takes_distances: find(inputs, "focus_distances_m").is_some(),
            gives_confidence: find(outputs, "confidence").is_some(),
        })
    }

    /// The slices of an `n`-slice stack the model takes (their indices).
    #[must_use]
    pub fn selected(&self, n: usize) -> std::ops::Range<usize> {
        match self.selection {
            SliceSelection::All => 0..n,
            SliceSelection::Last => n.saturating_sub(1)..n,
        }
    }

    /// Whether `focus_distances_m` (`None` = infinity) is the sweep the model was trained on:
    /// as many slices, each within 2 % of its distance. A model that takes the distances runs
    /// on any sweep, but is most accurate on this one.
    #[must_use]
    pub fn trained_on(&self, focus_distances_m: &[Option<f64>]) -> bool {
        self.trained_focus_distances_m.len() == focus_distances_m.len()
            && self
                .trained_focus_distances_m
                .iter()
                .zip(focus_distances_m)
                .all(|(a, b)| match (a, b) {
                    (None, None) => true,
                    (Some(a), Some(b)) => (a - b).abs() <= 0.02 * a.abs().max(b.abs()),
                    _ => false,
                })
    }

    /// Whether running it needs each slice's in-focus distance: it reads them, or it takes
    /// every slice and so must be checked against the sweep it was trained on (only the
    /// last-slice model needs neither).
    #[must_use]
    pub fn needs_distances(&self) -> bool {
        self.takes_distances || self.selection == SliceSelection::All
    }

    /// Checks a stream of `n`-slice stacks at `focus_distances_m` (`None` = infinity) against
    /// the model: a fixed-N model needs that N and, not reading the distances, the sweep it
    /// was trained on (within 2 %).
    ///
    /// # Errors
    /// [`ModelError::Mismatch`] naming both sides.
    pub fn check_stream(
        &self,
        n: usize,
        focus_distances_m: &[Option<f64>],
    ) -> Result<(), ModelError> {
        let taken = self.selected(n).len();
        if let Slices::Fixed(want) = self.slices {
            if taken != want {
                return Err(ModelError::Mismatch {
                    model_id: self.model_id.clone(),
                    model_side: format!("{want} slices"),
                    stream_side: format!("{n} slices"),
                    fix: "set sweep.slices to the model's count, or use a focus-volume model \
                          (any number of slices)",
                });
            }
        }
        if !self.takes_distances
            && self.selection == SliceSelection::All
            && !self.trained_on(focus_distances_m)
        {
            return Err(ModelError::Mismatch {
                model_id: self.model_id.clone(),
                model_side: format!(
                    "the sweep it was trained on (in-focus distances {} m)",
                    distances_text(&self.trained_focus_distances_m)
                ),
                stream_side: format!("{} m", distances_text(focus_distances_m)),
                fix: "sweep the focus as in training, or use a focus-volume model (it \
                      takes the distances as input)",
            });
        }
        Ok(())
    }
}

fn names(ports: &[Port]) -> String {
    let n: Vec<&str> = ports.iter().map(|p| p.name.as_str()).collect();
    format!("{n:?}")
}

/// In-focus distances as text (`inf` at infinity), for messages.
#[must_use]
pub fn distances_text(d: &[Option<f64>]) -> String {
    let t: Vec<String> = d
        .iter()
        .map(|x| x.map_or("inf".to_owned(), |v| format!("{v:.3}")))
        .collect();
    t.join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta(model: &str, slices: &str, selection: &str) -> BTreeMap<String, String> {
        [
            ("focusd.model_id", format!("{model}-abc")),
            ("focusd.model", model.to_owned()),
            ("focusd.slices", slices.to_owned()),
            ("focusd.slice_selection", selection.to_owned()),
            ("focusd.input_size", "224x224".to_owned()),
            ("focusd.output_size", "24x24".to_owned()),
            (
                "focusd.trained_focus_distances_m",
                "[null, 2.0, 1.0]".to_owned(),
            ),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_owned(), v))
        .collect()
    }

    fn port(name: &str, shape: &[i64]) -> Port {
        Port {
            name: name.to_owned(),
            shape: shape.to_vec(),
        }
    }

    fn volume() -> ModelFacts {
        ModelFacts::parse(
            &meta("focus-volume", "any", "all"),
            &[
                port("stack", &[-1, -1, 3, 224, 224]),
                port("focus_distances_m", &[-1, -1]),
            ],
            &[
                port("depth_m", &[-1, 24, 24]),
                port("confidence", &[-1, 24, 24]),
            ],
        )
        .expect("parse")
    }

    #[test]
    fn a_focus_volume_model_takes_any_sweep() {
        let m = volume();
        assert_eq!(m.slices, Slices::Any);
        assert!(m.takes_distances && m.gives_confidence);
        assert_eq!((m.input, m.output), ((224, 224), (24, 24)));
        m.check_stream(8, &[None; 8]).expect("any N");
        assert_eq!(m.selected(8), 0..8);
        // It runs on any sweep, but knows its own (within 2 %).
        assert!(m.trained_on(&[None, Some(2.03), Some(0.99)]));
        assert!(!m.trained_on(&[None, Some(2.1), Some(1.0)]));
        assert!(!m.trained_on(&[Some(9.0), Some(2.0), Some(1.0)]));
        assert!(!m.trained_on(&[None; 8]));
        assert!(m.needs_distances());
    }

    #[test]
    fn a_paper_model_needs_its_slice_count_and_sweep() {
        let m = ModelFacts::parse(
            &meta("paper", "3", "all"),
            &[port("stack", &[-1, 3, 3, 224, 224])],
            &[port("depth_m", &[-1, 24, 24])],
        )
        .expect("parse");
        assert!(!m.takes_distances && !m.gives_confidence);
        m.check_stream(3, &[None, Some(2.01), Some(1.0)])
            .expect("same sweep");
        let e = m.check_stream(4, &[None; 4]).expect_err("N").to_string();
        assert!(e.contains("takes 3 slices, the stream has 4 slices"), "{e}");
        let e = m
            .check_stream(3, &[None, Some(3.0), Some(1.0)])
            .expect_err("sweep")
            .to_string();
        assert!(
            e.contains("inf, 2.000, 1.000") && e.contains("inf, 3.000, 1.000"),
            "{e}"
        );
    }

    #[test]
    fn a_single_slice_model_takes_the_last_slice_of_any_stack() {
        let m = ModelFacts::parse(
            &meta("paper-single", "1", "last"),
            &[port("stack", &[-1, 1, 3, 224, 224])],
            &[port("depth_m", &[-1, 24, 24])],
        )
        .expect("parse");
        assert_eq!(m.selected(16), 15..16);
        m.check_stream(16, &[None; 16]).expect("one slice taken");
    }

    #[test]
    fn missing_metadata_and_wrong_shapes_are_named() {
        let mut md = meta("focus-volume", "any", "all");
        md.remove("focusd.output_size");
        let e = ModelFacts::parse(&md, &[], &[]).expect_err("missing");
        assert!(e.to_string().contains("\"focusd.output_size\""), "{e}");
        let e = ModelFacts::parse(
            &meta("focus-volume", "any", "all"),
            &[port("stack", &[-1, -1, 3, 128, 128])],
            &[port("depth_m", &[-1, 24, 24])],
        )
        .expect_err("shape")
        .to_string();
        assert!(
            e.contains("input \"stack\" is [?, ?, 3, 128, 128]")
                && e.contains("[?, ?, 3, 224, 224]"),
            "{e}"
        );
        let e = ModelFacts::parse(
            &meta("focus-volume", "any", "all"),
            &[port("stack", &[-1, -1, 3, 224, 224])],
            &[port("depth_m", &[-1, 12, 12])],
        )
        .expect_err("output")
        .to_string();
        assert!(e.contains("output \"depth_m\" is [?, 12, 12]"), "{e}");
        let mut md = meta("focus-volume", "any", "all");
        md.insert("focusd.input_size".into(), "224".into());
        let e = ModelFacts::parse(&md, &[], &[])
            .expect_err("size")
            .to_string();
        assert!(e.contains("WIDTHxHEIGHT"), "{e}");
    }
}
