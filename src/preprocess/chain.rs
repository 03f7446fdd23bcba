//! The preprocessing chain: a list of named, parameterised steps, parsed from one line of text.
//!
//! Syntax: `name` or `name(key=value, ...)`, steps separated by commas outside parentheses, e.g.
//! `calibrate,crop_center_resize(size=512),denoise,gaussian_blur(sigma=1.5)`. Every step and every
//! parameter is checked here: an unknown step or key is an error that names it and lists the valid
//! ones, so a typo in a config file never silently runs a default. `Display` writes a step back in
//! canonical form with every parameter resolved, which is what output headers record. This module
//! only parses; `super::run_pass` executes.

use std::collections::BTreeMap;
use std::fmt;

use super::PreprocessError;

/// Every step name; the transforms among them in the order of the paper's Table 4, which the study
/// keeps.
pub const STEP_NAMES: &[&str] = &[
    "calibrate",
    "crop_center_resize",
    "rotate",
    "crop",
    "center",
    "resize",
    "denoise",
    "exposure",
    "edge_enhance",
    "negative",
    "sharpen",
    "smooth",
    "contrast_stretch",
    "log_transform",
    "mode_filter",
    "min_filter",
    "max_filter",
    "median_filter",
    "gaussian_blur",
    "pepper_noise",
];

/// The chain the paper recommends (crop + center + resize, then denoise + Gaussian area blur),
/// after calibration.
pub const RECOMMENDED_CHAIN: &[&str] = &["calibrate", "crop_center_resize", "denoise", "gaussian_blur"];

/// How `gaussian_blur` computes its Gaussian.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BlurMethod {
    /// A sampled Gaussian kernel: what cv2 `GaussianBlur` computes on float images.
    Exact,
    /// Pillow's approximation by three extended box blurs, with replicated edges (what the paper's
    /// transform ran). On the 8-bit test card it is 0.7–1.9 levels off the exact Gaussian away from
    /// the edges for σ 1–4, and up to 58 levels at a corner hot pixel, which replication repeats
    /// (tests/preprocess_fixtures.rs measures both).
    Box,
}

impl BlurMethod {
    /// Every value of `method=`, as written in a chain.
    pub const NAMES: &'static [&'static str] = &["exact", "box"];

    pub fn name(self) -> &'static str {
        match self {
            BlurMethod::Exact => "exact",
            BlurMethod::Box => "box",
        }
    }

    fn from_name(name: &str) -> Option<BlurMethod> {
        match name {
            "exact" => Some(BlurMethod::Exact),
            "box" => Some(BlurMethod::Box),
            _ => None,
        }
    }
}

/// One step with its parameters resolved. Sizes are in pixels, angles in degrees, `None` means
/// "from `PreprocessConfig` or measured per frame" as documented on the field.
#[derive(Clone, Debug, PartialEq)]
pub enum Step {
    /// Bias, dark, flat, saturation mask, hot pixels and cosmic rays, background subtraction.
    Calibrate,
    /// Find the object, crop one window size for the whole pass around each centroid, resize.
    /// `size`: output side (None: `PreprocessConfig::size`); `window`: crop side in source pixels
    /// (None: from the largest object extent in the pass and `margin`).
    CropCenterResize {
        size: Option<usize>,
        window: Option<usize>,
        margin: f64,
    },
    /// Rotate about the frame centre, counter-clockwise in display orientation.
    Rotate {
        angle: f64,
    },
    /// Plain crop; `x`, `y` top-left corner (None: centred).
    Crop {
        width: usize,
        height: usize,
        x: Option<f64>,
        y: Option<f64>,
    },
    /// Shift so the object's centroid lands on the frame centre.
    Center,
    /// Resample to `width × height` (None: `PreprocessConfig::size`).
    Resize {
        width: Option<usize>,
        height: Option<usize>,
    },
    /// Non-local means. `h` None: `denoise_h_factor` × the frame's estimated noise σ. Runs only when
    /// that σ exceeds `denoise_noise_threshold`, unless `force`.
    Denoise {
        h: Option<f64>,
        template: usize,
        search: usize,
        force: bool,
    },
    /// Gamma correction (skimage `adjust_gamma`).
    Exposure {
        gamma: f64,
        gain: f64,
    },
    EdgeEnhance,
    Negative,
    Sharpen,
    Smooth,
    /// Percentile stretch (skimage `rescale_intensity(in_range=(p_low, p_high))`).
    ContrastStretch {
        low: f64,
        high: f64,
    },
    /// skimage `adjust_log`.
    LogTransform {
        gain: f64,
    },
    /// Pillow `ModeFilter`, over `levels` equal bins of the frame's range (0: exact values, which
    /// on float data never repeat, so the filter would change nothing).
    ModeFilter {
        size: usize,
        levels: usize,
    },
    MinFilter {
        size: usize,
    },
    MaxFilter {
        size: usize,
    },
    MedianFilter {
        size: usize,
    },
    /// Gaussian of σ `sigma`: by default exact (a sampled, normalised kernel over ±4σ with
    /// OpenCV's conventions, `gaussian::gaussian_blur`); `method=box` is Pillow's
    /// `GaussianBlur(radius=sigma)`, three extended box passes per axis (`filters::gaussian_blur_box`).
    GaussianBlur {
        sigma: f64,
        method: BlurMethod,
    },
    /// skimage `random_noise(mode="pepper", amount)`, reproducible from `seed` and the frame index.
    PepperNoise {
        amount: f64,
        seed: u64,
    },
}

impl Step {
    /// The step's name as written in a chain.
    pub fn name(&self) -> &'static str {
        match self {
            Step::Calibrate => "calibrate",
            Step::CropCenterResize { .. } => "crop_center_resize",
            Step::Rotate { .. } => "rotate",
            Step::Crop { .. } => "crop",
            Step::Center => "center",
            Step::Resize { .. } => "resize",
            Step::Denoise { .. } => "denoise",
            Step::Exposure { .. } => "exposure",
            Step::EdgeEnhance => "edge_enhance",
            Step::Negative => "negative",
            Step::Sharpen => "sharpen",
            Step::Smooth => "smooth",
            Step::ContrastStretch { .. } => "contrast_stretch",
            Step::LogTransform { .. } => "log_transform",
            Step::ModeFilter { .. } => "mode_filter",
            Step::MinFilter { .. } => "min_filter",
            Step::MaxFilter { .. } => "max_filter",
            Step::MedianFilter { .. } => "median_filter",
            Step::GaussianBlur { .. } => "gaussian_blur",
            Step::PepperNoise { .. } => "pepper_noise",
        }
    }

    /// Parse one step, `name` or `name(key=value, ...)`.
    pub fn parse(text: &str) -> Result<Step, PreprocessError> {
        let text = text.trim();
        let (name, args) = match text.find('(') {
            Some(open) => {
                let inner = text[open + 1..].strip_suffix(')').ok_or_else(|| PreprocessError::ChainSyntax {
                    text: text.to_string(),
                    reason: "missing closing parenthesis".into(),
                })?;
                (text[..open].trim(), inner)
            }
            None => (text, ""),
        };
        let mut p = Params::parse(name, args)?;
        let step = match name {
            "calibrate" => Step::Calibrate,
            "crop_center_resize" => Step::CropCenterResize {
                size: p.opt_usize("size")?,
                window: p.opt_usize("window")?,
                margin: p.f64("margin", 0.25)?,
            },
            "rotate" => Step::Rotate { angle: p.f64("angle", 10.0)? },
            "crop" => Step::Crop {
                width: p.usize("width", 512)?,
                height: p.usize("height", 512)?,
                x: p.opt_f64("x")?,
                y: p.opt_f64("y")?,
            },
            "center" => Step::Center,
            "resize" => Step::Resize { width: p.opt_usize("width")?, height: p.opt_usize("height")? },
            "denoise" => Step::Denoise {
                h: p.opt_f64("h")?,
                template: p.odd("template", 7)?,
                search: p.odd("search", 21)?,
                force: p.bool("force", false)?,
            },
            "exposure" => Step::Exposure { gamma: p.f64("gamma", 0.8)?, gain: p.f64("gain", 1.0)? },
            "edge_enhance" => Step::EdgeEnhance,
            "negative" => Step::Negative,
            "sharpen" => Step::Sharpen,
            "smooth" => Step::Smooth,
            "contrast_stretch" => Step::ContrastStretch { low: p.f64("low", 2.0)?, high: p.f64("high", 98.0)? },
            "log_transform" => Step::LogTransform { gain: p.f64("gain", 1.0)? },
            "mode_filter" => Step::ModeFilter { size: p.odd("size", 3)?, levels: p.usize("levels", 256)? },
            "min_filter" => Step::MinFilter { size: p.odd("size", 3)? },
            "max_filter" => Step::MaxFilter { size: p.odd("size", 3)? },
            "median_filter" => Step::MedianFilter { size: p.odd("size", 3)? },
            "gaussian_blur" => Step::GaussianBlur {
                sigma: p.f64("sigma", 2.0)?,
                method: p.choice("method", BlurMethod::Exact, BlurMethod::NAMES, BlurMethod::from_name)?,
            },
            "pepper_noise" => Step::PepperNoise { amount: p.f64("amount", 0.05)?, seed: p.usize("seed", 0)? as u64 },
            _ => return Err(PreprocessError::UnknownStep { name: name.to_string(), valid: STEP_NAMES.join(", ") }),
        };
        p.finish()?;
        step.check_ranges()?;
        Ok(step)
    }

    fn check_ranges(&self) -> Result<(), PreprocessError> {
        let bad = |key: &str, reason: &str| {
            Err(PreprocessError::BadParameter { step: self.name().into(), key: key.into(), reason: reason.into() })
        };
        match *self {
            Step::CropCenterResize { size: Some(0), .. } | Step::Resize { width: Some(0), .. } => {
                bad("size", "must be ≥ 1")
            }
            Step::Resize { height: Some(0), .. } => bad("height", "must be ≥ 1"),
            Step::CropCenterResize { window: Some(0), .. } => bad("window", "must be ≥ 1"),
            Step::CropCenterResize { margin, .. } if !(0.0..=10.0).contains(&margin) => {
                bad("margin", "must be in 0..10")
            }
            Step::Crop { width: 0, .. } | Step::Crop { height: 0, .. } => bad("width/height", "must be ≥ 1"),
            Step::Denoise { h: Some(h), .. } if !(h > 0.0 && h.is_finite()) => bad("h", "must be > 0"),
            Step::Exposure { gamma, .. } if !(gamma > 0.0 && gamma.is_finite()) => bad("gamma", "must be > 0"),
            Step::ContrastStretch { low, high } if !(0.0 <= low && low < high && high <= 100.0) => {
                bad("low/high", "need 0 ≤ low < high ≤ 100")
            }
            Step::GaussianBlur { sigma, .. } if !(0.0..=100.0).contains(&sigma) => bad("sigma", "must be in 0..100"),
            Step::PepperNoise { amount, .. } if !(0.0..=1.0).contains(&amount) => bad("amount", "must be in 0..1"),
            Step::Rotate { angle } if !angle.is_finite() => bad("angle", "must be finite"),
            _ => Ok(()),
        }
    }
}

impl fmt::Display for Step {
    /// Canonical text with every parameter written out (`None` ones omitted).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut kv: Vec<String> = Vec::new();
        let mut opt = |k: &str, v: Option<String>| {
            if let Some(v) = v {
                kv.push(format!("{k}={v}"));
            }
        };
        match self {
            Step::CropCenterResize { size, window, margin } => {
                opt("size", size.map(|v| v.to_string()));
                opt("window", window.map(|v| v.to_string()));
                opt("margin", Some(margin.to_string()));
            }
            Step::Rotate { angle } => opt("angle", Some(angle.to_string())),
            Step::Crop { width, height, x, y } => {
                opt("width", Some(width.to_string()));
                opt("height", Some(height.to_string()));
                opt("x", x.map(|v| v.to_string()));
                opt("y", y.map(|v| v.to_string()));
            }
            Step::Resize { width, height } => {
                opt("width", width.map(|v| v.to_string()));
                opt("height", height.map(|v| v.to_string()));
            }
            Step::Denoise { h, template, search, force } => {
                opt("h", h.map(|v| v.to_string()));
                opt("template", Some(template.to_string()));
                opt("search", Some(search.to_string()));
                opt("force", Some(force.to_string()));
            }
            Step::Exposure { gamma, gain } => {
                opt("gamma", Some(gamma.to_string()));
                opt("gain", Some(gain.to_string()));
            }
            Step::ContrastStretch { low, high } => {
                opt("low", Some(low.to_string()));
                opt("high", Some(high.to_string()));
            }
            Step::LogTransform { gain } => opt("gain", Some(gain.to_string())),
            Step::ModeFilter { size, levels } => {
                opt("size", Some(size.to_string()));
                opt("levels", Some(levels.to_string()));
            }
            Step::MinFilter { size } | Step::MaxFilter { size } | Step::MedianFilter { size } => {
                opt("size", Some(size.to_string()))
            }
            Step::GaussianBlur { sigma, method } => {
                opt("sigma", Some(sigma.to_string()));
                opt("method", Some(method.name().to_string()));
            }
            Step::PepperNoise { amount, seed } => {
                opt("amount", Some(amount.to_string()));
                opt("seed", Some(seed.to_string()));
            }
            Step::Calibrate | Step::Center | Step::EdgeEnhance | Step::Negative | Step::Sharpen | Step::Smooth => {}
        }
        if kv.is_empty() {
            write!(f, "{}", self.name())
        } else {
            write!(f, "{}({})", self.name(), kv.join(", "))
        }
    }
}

/// A parsed chain: the steps in the order they run.
#[derive(Clone, Debug, PartialEq)]
pub struct Chain {
    pub steps: Vec<Step>,
}

impl Chain {
    /// Parse a comma-separated chain (commas inside parentheses separate parameters, not steps).
    pub fn parse(text: &str) -> Result<Chain, PreprocessError> {
        let mut parts = Vec::new();
        let (mut depth, mut start) = (0i32, 0usize);
        for (i, c) in text.char_indices() {
            match c {
                '(' => depth += 1,
                ')' => depth -= 1,
                ',' if depth == 0 => {
                    parts.push(&text[start..i]);
                    start = i + 1;
                }
                _ => {}
            }
            if depth < 0 {
                return Err(PreprocessError::ChainSyntax { text: text.into(), reason: "unbalanced ')'".into() });
            }
        }
        if depth != 0 {
            return Err(PreprocessError::ChainSyntax { text: text.into(), reason: "unbalanced '('".into() });
        }
        parts.push(&text[start..]);
        let list: Vec<String> = parts.iter().map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect();
        Chain::from_list(&list)
    }

    /// One step per entry, as in the config file's `chain = [...]`.
    pub fn from_list(steps: &[String]) -> Result<Chain, PreprocessError> {
        let steps = steps.iter().map(|s| Step::parse(s)).collect::<Result<Vec<_>, _>>()?;
        Ok(Chain { steps })
    }

    /// The recommended chain (`RECOMMENDED_CHAIN` with defaults).
    pub fn recommended() -> Chain {
        Chain {
            steps: vec![
                Step::Calibrate,
                Step::CropCenterResize { size: None, window: None, margin: 0.25 },
                Step::Denoise { h: None, template: 7, search: 21, force: false },
                Step::GaussianBlur { sigma: 2.0, method: BlurMethod::Exact },
            ],
        }
    }

    /// Canonical text of the whole chain, as written into output headers.
    pub fn to_text(&self) -> String {
        self.steps.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(",")
    }
}

/// `key=value` arguments of one step; records which keys the step asked for so an unknown key can
/// be reported together with the valid ones.
struct Params {
    step: String,
    given: BTreeMap<String, String>,
    asked: Vec<&'static str>,
}

impl Params {
    fn parse(step: &str, args: &str) -> Result<Params, PreprocessError> {
        let mut given = BTreeMap::new();
        for arg in args.split(',').map(str::trim).filter(|a| !a.is_empty()) {
            let (k, v) = arg.split_once('=').ok_or_else(|| PreprocessError::ChainSyntax {
                text: arg.to_string(),
                reason: format!("parameter of `{step}` must be key=value"),
            })?;
            if given.insert(k.trim().to_string(), v.trim().to_string()).is_some() {
                return Err(PreprocessError::ChainSyntax {
                    text: arg.to_string(),
                    reason: format!("parameter `{}` given twice", k.trim()),
                });
            }
        }
        Ok(Params { step: step.to_string(), given, asked: Vec::new() })
    }

    fn raw(&mut self, key: &'static str) -> Option<String> {
        self.asked.push(key);
        self.given.remove(key)
    }

    fn bad(&self, key: &str, value: &str, want: &str) -> PreprocessError {
        PreprocessError::BadParameter {
            step: self.step.clone(),
            key: key.into(),
            reason: format!("`{value}` is not {want}"),
        }
    }

    fn opt_f64(&mut self, key: &'static str) -> Result<Option<f64>, PreprocessError> {
        match self.raw(key) {
            None => Ok(None),
            Some(v) => {
                v.parse::<f64>().ok().filter(|x| x.is_finite()).map(Some).ok_or_else(|| self.bad(key, &v, "a number"))
            }
        }
    }

    fn f64(&mut self, key: &'static str, default: f64) -> Result<f64, PreprocessError> {
        Ok(self.opt_f64(key)?.unwrap_or(default))
    }

    fn opt_usize(&mut self, key: &'static str) -> Result<Option<usize>, PreprocessError> {
        match self.raw(key) {
            None => Ok(None),
            Some(v) => v.parse::<usize>().map(Some).map_err(|_| self.bad(key, &v, "a non-negative integer")),
        }
    }

    fn usize(&mut self, key: &'static str, default: usize) -> Result<usize, PreprocessError> {
        Ok(self.opt_usize(key)?.unwrap_or(default))
    }

    fn odd(&mut self, key: &'static str, default: usize) -> Result<usize, PreprocessError> {
        let v = self.usize(key, default)?;
        if v % 2 == 0 || v > 99 {
            return Err(self.bad(key, &v.to_string(), "an odd size up to 99"));
        }
        Ok(v)
    }

    /// One of a fixed set of names, `parse` turning a valid one into its value.
    fn choice<T>(
        &mut self,
        key: &'static str,
        default: T,
        names: &[&str],
        parse: fn(&str) -> Option<T>,
    ) -> Result<T, PreprocessError> {
        match self.raw(key) {
            None => Ok(default),
            Some(v) => parse(&v).ok_or_else(|| self.bad(key, &v, &format!("one of {}", names.join(", ")))),
        }
    }

    fn bool(&mut self, key: &'static str, default: bool) -> Result<bool, PreprocessError> {
        match self.raw(key) {
            None => Ok(default),
            Some(v) => match v.as_str() {
                "true" | "1" | "yes" => Ok(true),
                "false" | "0" | "no" => Ok(false),
                _ => Err(self.bad(key, &v, "true or false")),
            },
        }
    }

    fn finish(self) -> Result<(), PreprocessError> {
        match self.given.into_keys().next() {
            None => Ok(()),
            Some(key) => Err(PreprocessError::UnknownParameter {
                step: self.step,
                key,
                valid: if self.asked.is_empty() { "(none)".into() } else { self.asked.join(", ") },
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_design_example_and_round_trips() {
        let chain = Chain::parse("calibrate,crop_center_resize(size=512),denoise,gaussian_blur(sigma=1.5)").unwrap();
        assert_eq!(chain.steps.len(), 4);
        assert_eq!(chain.steps[3], Step::GaussianBlur { sigma: 1.5, method: BlurMethod::Exact });
        assert!(matches!(chain.steps[1], Step::CropCenterResize { size: Some(512), .. }));
        assert_eq!(Chain::parse(&chain.to_text()).unwrap(), chain);
        let list: Vec<String> = RECOMMENDED_CHAIN.iter().map(|s| s.to_string()).collect();
        assert_eq!(Chain::from_list(&list).unwrap(), Chain::recommended());
    }

    #[test]
    fn every_step_name_parses() {
        for name in STEP_NAMES {
            let step = Step::parse(name).unwrap();
            assert_eq!(step.name(), *name);
        }
    }

    #[test]
    fn unknown_names_list_the_valid_ones() {
        let err = Chain::parse("calibrate,blurr").unwrap_err().to_string();
        assert!(err.contains("blurr") && err.contains("gaussian_blur"), "{err}");
        let err = Chain::parse("gaussian_blur(radius=2)").unwrap_err().to_string();
        assert!(err.contains("radius") && err.contains("sigma"), "{err}");
        assert!(Chain::parse("median_filter(size=4)").is_err());
        assert!(Chain::parse("denoise(h=3").is_err());
        assert!(Chain::parse("denoise(h=abc)").is_err());
    }

    #[test]
    fn blur_method_defaults_to_exact_and_rejects_unknown_values() {
        let exact = Step::parse("gaussian_blur(sigma=1.5)").unwrap();
        assert_eq!(exact, Step::GaussianBlur { sigma: 1.5, method: BlurMethod::Exact });
        assert_eq!(exact.to_string(), "gaussian_blur(sigma=1.5, method=exact)");
        let boxed = Step::parse("gaussian_blur(sigma=1.5, method=box)").unwrap();
        assert_eq!(boxed, Step::GaussianBlur { sigma: 1.5, method: BlurMethod::Box });
        assert_eq!(Step::parse(&boxed.to_string()).unwrap(), boxed);
        let err = Step::parse("gaussian_blur(method=pillow)").unwrap_err().to_string();
        assert!(
            err.contains("gaussian_blur")
                && err.contains("method")
                && err.contains("pillow")
                && err.contains("exact, box"),
            "{err}"
        );
    }
}
