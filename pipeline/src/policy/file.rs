//! The policy's file: one safetensors file (`<id>.policy.safetensors`) whose metadata holds the
//! format name, its version and a JSON header (config, vocabularies, classes, training report);
//! every number (standardisation, MLP and ridge weights) is an f32 tensor, so a reloaded policy
//! answers bit-identically.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};

use super::features::FeatureMap;
use super::net::{Dense, Mlp};
use super::ridge::Ridge;
use super::{LearnedPolicy, PolicyConfig, TrainReport};

pub const FORMAT_NAME: &str = "safeauto-policy";
/// Bumped whenever the layout of features or tensors changes; older files are refused.
pub const FORMAT_VERSION: u32 = 1;
pub const FILE_EXTENSION: &str = "policy.safetensors";

/// Why a policy file could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum PolicyFileError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("not a safetensors file: {source}")]
    NotSafetensors {
        #[source]
        source: safetensors::SafeTensorError,
    },
    #[error("not a policy file of this kind: metadata `format` is {found:?}, want {want:?}")]
    NotAPolicy { found: Option<String>, want: String },
    #[error(
        "policy file format version {found:?} is not supported (this build reads {FORMAT_VERSION})"
    )]
    UnsupportedVersion { found: String },
    #[error("policy file header: {source}")]
    Header {
        #[source]
        source: serde_json::Error,
    },
    #[error("policy file lacks tensor `{0}`")]
    MissingTensor(String),
    #[error("policy file tensor `{name}`: {detail}")]
    BadTensor { name: String, detail: String },
    #[error("policy id {0:?} is not a model id (letters, digits, `-` and `_` only)")]
    BadId(String),
    #[error("writing the policy file: {source}")]
    Serialize {
        #[source]
        source: safetensors::SafeTensorError,
    },
}

#[derive(Serialize, Deserialize)]
struct Header {
    id: String,
    config: PolicyConfig,
    predicates: Vec<String>,
    actions: Vec<String>,
    k: usize,
    video_dim: usize,
    classes: Vec<Vec<String>>,
    ensemble: usize,
    hidden_layers: usize,
    speed_range: (f32, f32),
    course_range: (f32, f32),
    report: TrainReport,
    /// Not part of the content id: calibration is added after training.
    #[serde(default)]
    mln_weights: BTreeMap<String, f64>,
}

pub(crate) struct Owned {
    name: String,
    shape: Vec<usize>,
    data: Vec<u8>,
}

fn bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

pub(crate) fn put(out: &mut Vec<Owned>, name: String, shape: Vec<usize>, v: &[f32]) {
    out.push(Owned {
        name,
        shape,
        data: bytes(v),
    })
}

/// An MLP's layers as `<kind><m>.hidden<l>` and `<kind><m>.head` weights and biases.
pub(crate) fn put_mlp(out: &mut Vec<Owned>, kind: &str, m: usize, mlp: &Mlp) {
    let layers = mlp
        .hidden
        .iter()
        .enumerate()
        .map(|(l, d)| (format!("{kind}{m}.hidden{l}"), d))
        .chain([(format!("{kind}{m}.head"), &mlp.head)]);
    for (name, d) in layers {
        put(out, format!("{name}.weight"), vec![d.out, d.inp], &d.w);
        put(out, format!("{name}.bias"), vec![d.out], &d.b);
    }
}

/// CRC-32 of a header (serialised without its id) and the tensors.
pub(crate) fn crc(header: &impl Serialize, tensors: &[Owned]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    // Serialising a plain struct of strings and numbers cannot fail.
    h.update(serde_json::to_string(header).unwrap_or_default().as_bytes());
    for t in tensors {
        h.update(t.name.as_bytes());
        h.update(&t.data);
    }
    h.finalize()
}

/// A safetensors file of `tensors` whose metadata names `format`, the version and `header`.
pub(crate) fn serialize(
    tensors: &[Owned],
    format: &str,
    header: &impl Serialize,
) -> Result<Vec<u8>, PolicyFileError> {
    let views = tensors
        .iter()
        .map(|t| {
            safetensors::tensor::TensorView::new(Dtype::F32, t.shape.clone(), &t.data)
                .map(|v| (t.name.clone(), v))
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(|source| PolicyFileError::Serialize { source })?;
    let head =
        serde_json::to_string(header).map_err(|source| PolicyFileError::Header { source })?;
    let meta = HashMap::from([
        ("format".to_string(), format.to_string()),
        ("version".to_string(), FORMAT_VERSION.to_string()),
        ("header".to_string(), head),
    ]);
    safetensors::serialize(views, Some(meta))
        .map_err(|source| PolicyFileError::Serialize { source })
}

/// The `format` metadata of a policy file (`None` when it has none).
pub(crate) fn format_of(buf: &[u8]) -> Result<Option<String>, PolicyFileError> {
    let (_, meta) = SafeTensors::read_metadata(buf)
        .map_err(|source| PolicyFileError::NotSafetensors { source })?;
    Ok(meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get("format").cloned()))
}

/// A policy file opened for reading: its tensors and its header.
pub(crate) struct Opened<'a> {
    st: SafeTensors<'a>,
}

/// Opens a file of `format` (one of [`FORMAT_NAME`]'s family) at this build's version and
/// parses its header.
pub(crate) fn open<'a, H: serde::de::DeserializeOwned>(
    buf: &'a [u8],
    format: &str,
) -> Result<(Opened<'a>, H), PolicyFileError> {
    let st = SafeTensors::deserialize(buf)
        .map_err(|source| PolicyFileError::NotSafetensors { source })?;
    let (_, meta) = SafeTensors::read_metadata(buf)
        .map_err(|source| PolicyFileError::NotSafetensors { source })?;
    let meta = meta.metadata().clone().unwrap_or_default();
    match meta.get("format") {
        Some(f) if f == format => {}
        found => {
            return Err(PolicyFileError::NotAPolicy {
                found: found.cloned(),
                want: format.to_string(),
            })
        }
    }
    match meta.get("version") {
        Some(v) if v.parse::<u32>() == Ok(FORMAT_VERSION) => {}
        found => {
            return Err(PolicyFileError::UnsupportedVersion {
                found: found.cloned().unwrap_or_else(|| "none".into()),
            })
        }
    }
    let h: H = serde_json::from_str(meta.get("header").map_or("", String::as_str))
        .map_err(|source| PolicyFileError::Header { source })?;
    Ok((Opened { st }, h))
}

impl Opened<'_> {
    pub(crate) fn get(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>, PolicyFileError> {
        let t = self
            .st
            .tensor(name)
            .map_err(|_| PolicyFileError::MissingTensor(name.to_string()))?;
        if t.dtype() != Dtype::F32 || t.shape() != shape {
            return Err(PolicyFileError::BadTensor {
                name: name.to_string(),
                detail: format!("{:?} {:?}, want F32 {:?}", t.dtype(), t.shape(), shape),
            });
        }
        Ok(t.data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }

    fn dense(&self, name: String, inp: usize, out: usize) -> Result<Dense, PolicyFileError> {
        Ok(Dense {
            w: self.get(&format!("{name}.weight"), &[out, inp])?,
            b: self.get(&format!("{name}.bias"), &[out])?,
            inp,
            out,
        })
    }

    /// The MLP [`put_mlp`] wrote: `layers` hidden layers of `hidden` over `dim` inputs.
    pub(crate) fn mlp(
        &self,
        kind: &str,
        m: usize,
        (dim, hidden, layers): (usize, usize, usize),
        outputs: usize,
    ) -> Result<Mlp, PolicyFileError> {
        let mut out = Vec::with_capacity(layers);
        let mut width = dim;
        for l in 0..layers {
            out.push(self.dense(format!("{kind}{m}.hidden{l}"), width, hidden)?);
            width = hidden;
        }
        Ok(Mlp {
            hidden: out,
            head: self.dense(format!("{kind}{m}.head"), width, outputs)?,
        })
    }
}

fn tensors(p: &LearnedPolicy) -> Vec<Owned> {
    let mut out = Vec::new();
    let dim = p.features.mean.len();
    put(
        &mut out,
        "features.mean".into(),
        vec![dim],
        &p.features.mean,
    );
    put(&mut out, "features.std".into(), vec![dim], &p.features.std);
    for (m, mlp) in p.action_members.iter().enumerate() {
        put_mlp(&mut out, "action", m, mlp);
    }
    for (m, mlp) in p.speed_members.iter().enumerate() {
        put_mlp(&mut out, "speed", m, mlp);
    }
    put(&mut out, "course.mean".into(), vec![dim], &p.course.mean);
    put(&mut out, "course.std".into(), vec![dim], &p.course.std);
    put(&mut out, "course.weight".into(), vec![dim], &p.course.w);
    put(&mut out, "course.bias".into(), vec![1], &[p.course.b]);
    out
}

fn header(p: &LearnedPolicy, id: &str) -> Header {
    Header {
        id: id.to_string(),
        config: p.config.clone(),
        predicates: p.features.predicates.clone(),
        actions: p.features.actions.clone(),
        k: p.features.k,
        video_dim: p.features.video_dim,
        classes: p.classes.clone(),
        ensemble: p.action_members.len(),
        hidden_layers: p.action_members.first().map_or(0, |m| m.hidden.len()),
        speed_range: p.speed_range,
        course_range: p.course_range,
        report: p.report.clone(),
        mln_weights: p.mln_weights.clone(),
    }
}

/// `policy-` and 8 hex digits of a CRC-32 over the header (without id) and every tensor.
pub(crate) fn content_id(p: &LearnedPolicy) -> String {
    let mut head = header(p, "");
    head.mln_weights.clear();
    format!("policy-{:08x}", crc(&head, &tensors(p)))
}

fn valid_id(id: &str) -> bool {
    !id.is_empty()
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

impl LearnedPolicy {
    pub fn to_bytes(&self) -> Result<Vec<u8>, PolicyFileError> {
        serialize(&tensors(self), FORMAT_NAME, &header(self, &self.id))
    }

    pub fn from_bytes(buf: &[u8]) -> Result<LearnedPolicy, PolicyFileError> {
        let (file, h): (_, Header) = open(buf, FORMAT_NAME)?;
        let mut features = FeatureMap {
            predicates: h.predicates,
            actions: h.actions,
            k: h.k,
            video_dim: h.video_dim,
            mean: Vec::new(),
            std: Vec::new(),
        };
        let dim = features.dim();
        features.mean = file.get("features.mean", &[dim])?;
        features.std = file.get("features.std", &[dim])?;
        let shape = (dim, h.config.hidden, h.hidden_layers);
        let action_members = (0..h.ensemble)
            .map(|m| file.mlp("action", m, shape, h.classes.len()))
            .collect::<Result<Vec<_>, _>>()?;
        let speed_members = (0..h.ensemble)
            .map(|m| file.mlp("speed", m, shape, 1))
            .collect::<Result<Vec<_>, _>>()?;
        let course = Ridge {
            mean: file.get("course.mean", &[dim])?,
            std: file.get("course.std", &[dim])?,
            w: file.get("course.weight", &[dim])?,
            b: file.get("course.bias", &[1])?[0],
        };
        Ok(LearnedPolicy {
            id: h.id,
            config: h.config,
            features,
            classes: h.classes,
            action_members,
            speed_members,
            course,
            speed_range: h.speed_range,
            course_range: h.course_range,
            report: h.report,
            mln_weights: h.mln_weights,
        })
    }

    pub fn save(&self, path: &Path) -> Result<(), PolicyFileError> {
        write(path, &self.to_bytes()?)
    }

    pub fn load(path: &Path) -> Result<LearnedPolicy, PolicyFileError> {
        LearnedPolicy::from_bytes(&read(path)?)
    }

    /// The file a policy with this id has in `dir`.
    pub fn path_in(dir: &Path, id: &str) -> Result<PathBuf, PolicyFileError> {
        path_in(dir, id)
    }

    /// Writes `dir/<id>.policy.safetensors` (creating `dir`) and returns its path.
    pub fn save_in(&self, dir: &Path) -> Result<PathBuf, PolicyFileError> {
        write_in(dir, &self.id, &self.to_bytes()?)
    }

    /// Loads the policy `id` saved in `dir` by [`LearnedPolicy::save_in`].
    pub fn load_by_id(dir: &Path, id: &str) -> Result<LearnedPolicy, PolicyFileError> {
        LearnedPolicy::load(&LearnedPolicy::path_in(dir, id)?)
    }
}

fn path_in(dir: &Path, id: &str) -> Result<PathBuf, PolicyFileError> {
    if !valid_id(id) {
        return Err(PolicyFileError::BadId(id.to_string()));
    }
    Ok(dir.join(format!("{id}.{FILE_EXTENSION}")))
}

fn write(path: &Path, buf: &[u8]) -> Result<(), PolicyFileError> {
    std::fs::write(path, buf).map_err(|source| PolicyFileError::Io {
        path: path.display().to_string(),
        source,
    })
}

pub(crate) fn read(path: &Path) -> Result<Vec<u8>, PolicyFileError> {
    std::fs::read(path).map_err(|source| PolicyFileError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// Writes `dir/<id>.policy.safetensors` (creating `dir`) and returns its path.
pub(crate) fn write_in(dir: &Path, id: &str, buf: &[u8]) -> Result<PathBuf, PolicyFileError> {
    std::fs::create_dir_all(dir).map_err(|source| PolicyFileError::Io {
        path: dir.display().to_string(),
        source,
    })?;
    let path = path_in(dir, id)?;
    write(&path, buf)?;
    Ok(path)
}
