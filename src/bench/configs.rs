//! The benchmark's configuration list: a TOML file (`config/bench.toml`) of named configurations,
//! each a patch over the built-in stage defaults, so users can add their own without code.
//!
//! A patch is applied to the defaults *read at run time* (`TrainConfig::default()` and friends are
//! serialised, the patch's keys overwrite theirs, and the result is deserialised with the stage's
//! own `deny_unknown_fields` checks), so the list never copies the trainer's numbers and a typo in a
//! key is an error naming the configuration. This module only parses and merges; running is
//! `bench::run_case`'s job.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::pipeline::PipelineConfig;

/// Errors of reading the configuration list.
#[derive(Debug, thiserror::Error)]
pub enum BenchConfigError {
    #[error("{origin}: {reason}")]
    Parse { origin: String, reason: String },
    #[error("{origin}: configuration {name:?}: [{section}] {reason}")]
    Patch { origin: String, name: String, section: &'static str, reason: String },
}

/// Compute backend a configuration asks for.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BackendChoice {
    /// The rayon reference kernels.
    #[default]
    Cpu,
    /// The wgpu compute shaders (`train.backend = "gpu"`): a hardware GPU, or the adapter the base
    /// configuration names; without one the row reports why it did not run.
    Gpu,
}

/// Settings shared by every configuration of the list (`[bench]`).
#[derive(Clone, Debug, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BenchSettings {
    /// Simulator presets every configuration runs on ("reference", "wide", "dim", "tiny").
    pub presets: Vec<String>,
    /// Noise seed of the simulated passes.
    pub seed: u64,
    /// Held-out evaluations along training (at evenly spaced steps, plus the end).
    pub samples: u64,
    /// Patches applied to every configuration before its own (budgets, resolution).
    pub train: toml::Table,
    pub preprocess: toml::Table,
    pub eval: toml::Table,
}

impl Default for BenchSettings {
    fn default() -> Self {
        BenchSettings {
            presets: vec!["reference".into(), "wide".into(), "dim".into()],
            seed: 0,
            samples: 4,
            train: toml::Table::new(),
            preprocess: toml::Table::new(),
            eval: toml::Table::new(),
        }
    }
}

/// One named configuration (`[[config]]`).
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BenchEntry {
    pub name: String,
    #[serde(default)]
    pub backend: BackendChoice,
    /// Keys of `[train]`, `[preprocess]`, `[eval]` of satd.toml that differ from the defaults.
    #[serde(default)]
    pub train: toml::Table,
    #[serde(default)]
    pub preprocess: toml::Table,
    #[serde(default)]
    pub eval: toml::Table,
    /// For the skip measurements: this entry is `skip_of` with the named skip turned
    /// off, so the pair shows the time the skip saves and the error it costs.
    #[serde(default)]
    pub skip_of: Option<String>,
    /// Evaluations along training for this entry (default `[bench].samples`); 0 = only at the end,
    /// for slow configurations whose pose fits would dominate the run.
    #[serde(default)]
    pub samples: Option<u64>,
    #[serde(default)]
    pub skip: Option<String>,
}

/// A parsed configuration list.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BenchFile {
    #[serde(default)]
    pub bench: BenchSettings,
    #[serde(rename = "config", default)]
    pub configs: Vec<BenchEntry>,
}

impl BenchFile {
    /// Parses a list; `origin` names it in errors (a path or "built-in quick list").
    pub fn parse(text: &str, origin: &str) -> Result<BenchFile, BenchConfigError> {
        let file: BenchFile = toml::from_str(text)
            .map_err(|e| BenchConfigError::Parse { origin: origin.to_string(), reason: e.to_string() })?;
        if file.configs.is_empty() {
            return Err(BenchConfigError::Parse { origin: origin.to_string(), reason: "no [[config]] entries".into() });
        }
        let mut seen = std::collections::HashSet::new();
        for c in &file.configs {
            if !seen.insert(c.name.as_str()) {
                return Err(BenchConfigError::Parse {
                    origin: origin.to_string(),
                    reason: format!("configuration {:?} appears twice", c.name),
                });
            }
            if let Some(base) = &c.skip_of {
                if !file.configs.iter().any(|o| &o.name == base) {
                    return Err(BenchConfigError::Parse {
                        origin: origin.to_string(),
                        reason: format!("{:?}: skip_of names no configuration {base:?}", c.name),
                    });
                }
            }
        }
        // Every patch must apply now, so a typo fails before an hour of training.
        for c in &file.configs {
            file.pipeline_for(c, &PipelineConfig::default(), origin)?;
        }
        Ok(file)
    }

    /// `base` with the shared patches and then the entry's own applied.
    pub fn pipeline_for(
        &self,
        entry: &BenchEntry,
        base: &PipelineConfig,
        origin: &str,
    ) -> Result<PipelineConfig, BenchConfigError> {
        let err = |section: &'static str| {
            let name = entry.name.clone();
            move |reason: String| BenchConfigError::Patch {
                origin: origin.to_string(),
                name: name.clone(),
                section,
                reason,
            }
        };
        let mut cfg = base.clone();
        cfg.train = patched(&patched(&cfg.train, &self.bench.train).map_err(err("train"))?, &entry.train)
            .map_err(err("train"))?;
        cfg.preprocess =
            patched(&patched(&cfg.preprocess, &self.bench.preprocess).map_err(err("preprocess"))?, &entry.preprocess)
                .map_err(err("preprocess"))?;
        cfg.eval =
            patched(&patched(&cfg.eval, &self.bench.eval).map_err(err("eval"))?, &entry.eval).map_err(err("eval"))?;
        cfg.train.validate().map_err(|e| err("train")(e.to_string()))?;
        Ok(cfg)
    }
}

/// `value` with the keys of `patch` overwritten, through the type's own deserialiser.
pub fn patched<T: Serialize + DeserializeOwned>(value: &T, patch: &toml::Table) -> Result<T, String> {
    if patch.is_empty() {
        return toml::Value::try_from(value)
            .map_err(|e| e.to_string())?
            .try_into()
            .map_err(|e: toml::de::Error| e.to_string());
    }
    let mut table = match toml::Value::try_from(value).map_err(|e| e.to_string())? {
        toml::Value::Table(t) => t,
        _ => return Err("settings do not serialise to a table".into()),
    };
    for (k, v) in patch {
        table.insert(k.clone(), v.clone());
    }
    toml::Value::Table(table).try_into().map_err(|e: toml::de::Error| e.message().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::{FieldKind, TrainConfig};

    #[test]
    fn a_patch_changes_only_its_keys_and_typos_are_errors() {
        let mut patch = toml::Table::new();
        patch.insert("field".into(), toml::Value::String("mlp".into()));
        patch.insert("max_steps".into(), toml::Value::Integer(7));
        let p: TrainConfig = patched(&TrainConfig::default(), &patch).unwrap();
        assert_eq!(p.field, FieldKind::Mlp);
        assert_eq!(p.max_steps, 7);
        assert_eq!(TrainConfig { field: FieldKind::Mlp, max_steps: 7, ..TrainConfig::default() }, p);
        patch.insert("max_stpes".into(), toml::Value::Integer(7));
        assert!(patched(&TrainConfig::default(), &patch).unwrap_err().contains("max_stpes"));
    }

    #[test]
    fn the_shipped_lists_parse() {
        for (text, origin) in [
            (include_str!("../../config/bench.toml"), "bench.toml"),
            (include_str!("../../config/bench-quick.toml"), "bench-quick.toml"),
            (include_str!("../../config/bench-mlp.toml"), "bench-mlp.toml"),
        ] {
            let f = BenchFile::parse(text, origin).unwrap();
            assert!(f.configs.len() >= 2, "{origin}");
        }
    }

    #[test]
    fn the_mlp_list_repeats_the_full_lists_rows() {
        let full = BenchFile::parse(include_str!("../../config/bench.toml"), "bench.toml").unwrap();
        let mlp = BenchFile::parse(include_str!("../../config/bench-mlp.toml"), "bench-mlp.toml").unwrap();
        let key = |e: &BenchEntry| format!("{:?}", (&e.backend, &e.train, &e.preprocess, &e.eval, e.samples));
        for e in &mlp.configs {
            let twin = full.configs.iter().find(|f| f.name == e.name).expect("row missing from bench.toml");
            assert_eq!(key(e), key(twin), "row {} differs between the lists", e.name);
        }
        assert_eq!(format!("{:?}", mlp.bench), format!("{:?}", full.bench));
    }
}
