//! The demonstration dataset: JSON lines, one frame per line (README "Dataset format").
//!
//! The reader validates every line and reports the first bad one as `file:line: reason`.

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::object::validate_objects;
pub use crate::object::ObjectBox;

/// One line of a dataset file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetFrame {
    pub episode: String,
    pub step: u64,
    pub objects: Vec<ObjectBox>,
    /// Simulator stage predicates: evaluation only, never used to train the reward.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub stages: BTreeMap<String, bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub success: Option<bool>,
}

/// A whole trajectory, frames in step order.
#[derive(Debug, Clone)]
pub struct Episode {
    pub id: String,
    pub source: PathBuf,
    pub frames: Vec<DatasetFrame>,
    /// From the last frame's `success` when present, else from the file name
    /// (a file whose name contains `fail` holds failures).
    pub success: bool,
}

impl Episode {
    pub fn len(&self) -> usize {
        self.frames.len()
    }
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }
}

#[derive(Debug, Clone)]
pub struct Dataset {
    pub episodes: Vec<Episode>,
    /// 2 (planar) or 3 (ManiSkill3); fixed for a dataset.
    pub box_dim: usize,
}

/// A copy of `data` in which no object is a robot.
pub fn without_robot_flags(data: &Dataset) -> Dataset {
    let mut d = data.clone();
    d.episodes
        .iter_mut()
        .flat_map(|e| &mut e.frames)
        .flat_map(|f| &mut f.objects)
        .for_each(|o| o.robot = false);
    d
}

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{}:{line}: {reason}", path.display())]
    Line {
        path: PathBuf,
        line: usize,
        reason: String,
    },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: {reason}", path.display())]
    Empty { path: PathBuf, reason: String },
}

impl Dataset {
    /// Reads every `*.jsonl` file of a directory (sorted by name), or one file.
    pub fn read(path: &Path) -> Result<Self, DatasetError> {
        let files = if path.is_dir() {
            let rd = std::fs::read_dir(path).map_err(|source| DatasetError::Io {
                path: path.into(),
                source,
            })?;
            let mut files: Vec<PathBuf> = rd
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "jsonl"))
                .collect();
            files.sort();
            files
        } else {
            vec![path.to_path_buf()]
        };
        if files.is_empty() {
            return Err(DatasetError::Empty {
                path: path.into(),
                reason: "no *.jsonl files".into(),
            });
        }
        let mut reader = Reader::default();
        for file in &files {
            let text = std::fs::read_to_string(file).map_err(|source| DatasetError::Io {
                path: file.clone(),
                source,
            })?;
            reader.read_str(file, &text)?;
        }
        reader.finish(path)
    }

    pub fn successes(&self) -> impl Iterator<Item = &Episode> {
        self.episodes.iter().filter(|e| e.success)
    }
    pub fn failures(&self) -> impl Iterator<Item = &Episode> {
        self.episodes.iter().filter(|e| !e.success)
    }
}

/// Incremental reader: files are fed one at a time so errors carry their line.
#[derive(Default)]
pub struct Reader {
    episodes: Vec<Episode>,
    index: HashMap<String, usize>,
    box_dim: Option<usize>,
}

impl Reader {
    pub fn read_str(&mut self, path: &Path, text: &str) -> Result<(), DatasetError> {
        let failure_file = path
            .file_name()
            .map(|n| n.to_string_lossy().to_lowercase().contains("fail"))
            .unwrap_or(false);
        for (i, line) in text.lines().enumerate() {
            let err = |reason: String| DatasetError::Line {
                path: path.into(),
                line: i + 1,
                reason,
            };
            if line.trim().is_empty() {
                continue;
            }
            let frame: DatasetFrame =
                serde_json::from_str(line).map_err(|e| err(format!("invalid frame: {e}")))?;
            if frame.episode.is_empty() {
                return Err(err("episode: empty episode id".into()));
            }
            let dim =
                validate_objects(&frame.objects, self.box_dim).map_err(|e| err(e.to_string()))?;
            if let Some(dim) = dim {
                self.box_dim.get_or_insert(dim);
            }
            let idx = match self.index.get(&frame.episode) {
                Some(&idx) => {
                    let ep = &self.episodes[idx];
                    if ep.source != path {
                        return Err(err(format!(
                            "episode: '{}' already appears in {}",
                            frame.episode,
                            ep.source.display()
                        )));
                    }
                    let last = ep.frames.last().map(|f| f.step).unwrap_or(0);
                    if frame.step <= last {
                        return Err(err(format!(
                            "step: {} does not follow step {last} of episode '{}'",
                            frame.step, frame.episode
                        )));
                    }
                    idx
                }
                None => {
                    self.index
                        .insert(frame.episode.clone(), self.episodes.len());
                    self.episodes.push(Episode {
                        id: frame.episode.clone(),
                        source: path.into(),
                        frames: Vec::new(),
                        success: !failure_file,
                    });
                    self.episodes.len() - 1
                }
            };
            self.episodes[idx].frames.push(frame);
        }
        Ok(())
    }

    pub fn finish(mut self, path: &Path) -> Result<Dataset, DatasetError> {
        for ep in &mut self.episodes {
            if let Some(s) = ep.frames.last().and_then(|f| f.success) {
                ep.success = s;
            }
        }
        let box_dim = self.box_dim.ok_or_else(|| DatasetError::Empty {
            path: path.into(),
            reason: "no frame with a non-robot or robot object".into(),
        })?;
        Ok(Dataset {
            episodes: self.episodes,
            box_dim,
        })
    }
}

impl fmt::Display for Dataset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = self.successes().count();
        let frames: usize = self.episodes.iter().map(|e| e.len()).sum();
        write!(
            f,
            "{} episodes ({s} successful, {} failed), {frames} frames, {}D boxes",
            self.episodes.len(),
            self.episodes.len() - s,
            self.box_dim
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read(text: &str) -> Result<Dataset, DatasetError> {
        let mut r = Reader::default();
        let p = Path::new("demos.jsonl");
        r.read_str(p, text)?;
        r.finish(p)
    }

    const OK: &str = r#"{"episode":"e","step":0,"objects":[{"id":"a","class":"block","robot":false,"center":[0.1,0.2],"half_extents":[0.01,0.01]}]}"#;

    #[test]
    fn reads_a_valid_frame() {
        let d = read(OK).unwrap();
        assert_eq!(d.box_dim, 2);
        assert_eq!(d.episodes.len(), 1);
        assert!(d.episodes[0].success);
    }

    #[test]
    fn reports_file_and_line() {
        let text = format!("{OK}\n{{not json}}\n");
        let e = read(&text).unwrap_err().to_string();
        assert!(e.starts_with("demos.jsonl:2: invalid frame"), "{e}");
    }

    #[test]
    fn rejects_nan_dimension_and_steps() {
        // JSON has no NaN/Inf: an overflowing literal fails at parse time, with its column.
        let inf = OK.replace("0.2]", "1e999]");
        let e = read(&inf).unwrap_err().to_string();
        assert!(
            e.starts_with("demos.jsonl:1: invalid frame: number out of range"),
            "{e}"
        );
        let mut nan: DatasetFrame = serde_json::from_str(OK).unwrap();
        nan.objects[0].center[1] = f32::NAN;
        assert_eq!(
            validate_objects(&nan.objects, None).unwrap_err().field,
            "objects[0].center[1]"
        );

        let dim3 = OK.replace("[0.1,0.2]", "[0.1,0.2,0.3]");
        let e = read(&dim3).unwrap_err().to_string();
        assert!(e.contains("objects[0].half_extents"), "{e}");

        let other = OK
            .replace("[0.1,0.2]", "[0.1,0.2,0.3]")
            .replace("[0.01,0.01]", "[0.01,0.01,0.01]")
            .replace("\"step\":0", "\"step\":1");
        let e = read(&format!("{OK}\n{other}")).unwrap_err().to_string();
        assert!(
            e.starts_with("demos.jsonl:2:") && e.contains("3D box in a 2D dataset"),
            "{e}"
        );

        let e = read(&format!("{OK}\n{OK}")).unwrap_err().to_string();
        assert!(e.starts_with("demos.jsonl:2: step"), "{e}");

        let neg = OK.replace("[0.01,0.01]", "[-0.01,0.01]");
        assert!(read(&neg)
            .unwrap_err()
            .to_string()
            .contains("objects[0].half_extents[0]"));

        let dup = OK.replace(
            "]}]}",
            "]},{\"id\":\"a\",\"class\":\"block\",\"center\":[0,0],\"half_extents\":[0,0]}]}",
        );
        assert!(read(&dup)
            .unwrap_err()
            .to_string()
            .contains("objects[1].id: duplicate"));
        assert!(read("").is_err());
    }

    #[test]
    fn failures_from_flag_or_file_name() {
        let failed = OK.replace("]}]}", "]}],\"success\":false}");
        assert!(!read(&failed).unwrap().episodes[0].success);
        let mut r = Reader::default();
        let p = Path::new("failures.jsonl");
        r.read_str(p, OK).unwrap();
        assert!(!r.finish(p).unwrap().episodes[0].success);
    }
}
