//! The Grasp-Anything / VCoT-GraspSet layout, read as downloaded:
//! `image/<scene>.jpg`, `grasp_label_positive/<scene>_<k>.pt` (N×6 tensors:
//! quality, x, y, w, h, θ°), `mask/<scene>_<k>.npy`, and split CSVs with rows
//! `<scene>_<k>,object,description` (no header).
//!
//! Also graspd's own layout (`graspd sim dataset`, docs/sim-dataset.md): `labels.jsonl`
//! beside `images/`, one line per object with its image, name, box and grasps. A folder
//! with a `labels.jsonl` and without Grasp-Anything's `image/` and `grasp_label_positive/`
//! is read that way.

use std::path::{Path, PathBuf};

use super::torchfile;
use crate::grasp::GraspRect;

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}:{line}: {msg}")]
    Split { path: String, line: usize, msg: String },
    #[error("{path}:{line}: {source}")]
    LabelsLine {
        path: String,
        line: usize,
        #[source]
        source: serde_json::Error,
    },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{}: no `{missing}/` folder (expected the Grasp-Anything layout) and no `{LABELS_JSONL}` (graspd's layout)",
        root.display()
    )]
    NotADataset { root: PathBuf, missing: &'static str },
    #[error(transparent)]
    Labels(#[from] torchfile::TorchFileError),
    #[error("{path}: {msg}")]
    Bad { path: String, msg: String },
}

/// One row of a split file.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleRef {
    /// `<scene>_<k>`
    pub id: String,
    pub scene: String,
    pub object: String,
    pub description: String,
}

/// A ground-truth grasp in the 416-px image and its dataset quality score.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GtGrasp {
    pub quality: f64,
    pub rect: GraspRect,
}

/// Splits one CSV line, honouring double quotes (descriptions contain commas).
fn csv_fields(line: &str) -> Vec<String> {
    let mut out = vec![String::new()];
    let mut quoted = false;
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '"' if quoted && chars.peek() == Some(&'"') => {
                chars.next();
                out.last_mut().unwrap().push('"');
            }
            '"' => quoted = !quoted,
            ',' if !quoted => out.push(String::new()),
            _ => out.last_mut().unwrap().push(c),
        }
    }
    out
}

pub fn read_split(path: &Path) -> Result<Vec<SampleRef>, DatasetError> {
    let p = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| DatasetError::Io { path: path.to_owned(), source })?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim_end_matches('\r');
        if line.trim().is_empty() {
            continue;
        }
        let err = |msg: String| DatasetError::Split { path: p.clone(), line: i + 1, msg };
        let f = csv_fields(line);
        if f.len() < 2 {
            return Err(err(format!("expected `id,object,description`, got {} field(s)", f.len())));
        }
        let id = f[0].trim().to_string();
        let Some((scene, k)) = id.rsplit_once('_') else {
            return Err(err(format!("grasp id `{id}` is not `<scene>_<k>`")));
        };
        if k.parse::<u32>().is_err() || scene.is_empty() {
            return Err(err(format!("grasp id `{id}` is not `<scene>_<k>`")));
        }
        let object = f[1].trim().to_string();
        if object.is_empty() {
            return Err(err(format!("sample `{id}` has no object name")));
        }
        out.push(SampleRef {
            scene: scene.to_string(),
            id,
            object,
            description: f.get(2).cloned().unwrap_or_default(),
        });
    }
    Ok(out)
}

pub struct Dataset {
    pub root: PathBuf,
    /// The `labels.jsonl` layout's rows, in file order.
    jsonl: Option<Vec<JsonlRow>>,
    /// id → row of `jsonl`.
    index: std::collections::HashMap<String, usize>,
}

/// The fields of a `labels.jsonl` line that scoring needs (others are ignored).
#[derive(Debug, Clone, serde::Deserialize)]
struct JsonlRow {
    id: String,
    image: String,
    object: String,
    #[serde(default)]
    split: String,
    #[serde(rename = "box")]
    bbox: [u32; 4],
    grasps: Vec<[f64; 5]>,
}

/// Name of the label file of graspd's own layout.
pub const LABELS_JSONL: &str = "labels.jsonl";

fn read_labels_jsonl(path: &Path) -> Result<Vec<JsonlRow>, DatasetError> {
    let p = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| DatasetError::Io { path: path.to_owned(), source })?;
    let mut rows: Vec<JsonlRow> = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let err = |msg: String| DatasetError::Split { path: p.clone(), line: i + 1, msg };
        let row: JsonlRow = serde_json::from_str(line).map_err(|source| DatasetError::LabelsLine {
            path: p.clone(),
            line: i + 1,
            source,
        })?;
        if row.object.trim().is_empty() {
            return Err(err(format!("sample `{}` has no object name", row.id)));
        }
        if row.grasps.is_empty() {
            return Err(err(format!("sample `{}` has no grasps", row.id)));
        }
        if !seen.insert(row.id.clone()) {
            return Err(err(format!("sample id `{}` appears twice", row.id)));
        }
        rows.push(row);
    }
    Ok(rows)
}

impl Dataset {
    pub fn open(root: &Path) -> Result<Dataset, DatasetError> {
        // A Grasp-Anything folder may hold a `labels.jsonl` of its own (models/convert_dataset.py
        // writes one, in another schema): its folders decide.
        let grasp_anything = root.join("image").is_dir() && root.join("grasp_label_positive").is_dir();
        let labels = root.join(LABELS_JSONL);
        if !grasp_anything && labels.is_file() {
            let rows = read_labels_jsonl(&labels)?;
            let index = rows.iter().enumerate().map(|(i, r)| (r.id.clone(), i)).collect();
            return Ok(Dataset { root: root.to_path_buf(), jsonl: Some(rows), index });
        }
        for sub in ["image", "grasp_label_positive"] {
            if !root.join(sub).is_dir() {
                return Err(DatasetError::NotADataset { root: root.to_path_buf(), missing: sub });
            }
        }
        Ok(Dataset { root: root.to_path_buf(), jsonl: None, index: Default::default() })
    }

    /// True for graspd's `labels.jsonl` layout.
    pub fn has_labels_jsonl(&self) -> bool {
        self.jsonl.is_some()
    }

    /// The samples of the `labels.jsonl` layout, optionally of one split (its `split`
    /// field); empty for the Grasp-Anything layout (its split CSVs say which).
    pub fn jsonl_samples(&self, split: Option<&str>) -> Vec<SampleRef> {
        self.jsonl
            .iter()
            .flatten()
            .filter(|r| split.is_none_or(|s| r.split == s))
            .map(|r| SampleRef {
                id: r.id.clone(),
                scene: r.image.clone(),
                object: r.object.clone(),
                description: String::new(),
            })
            .collect()
    }

    fn row(&self, s: &SampleRef) -> Option<&JsonlRow> {
        self.jsonl.as_ref()?.get(*self.index.get(&s.id)?)
    }

    /// The ground-truth box `[x_min, y_min, x_max, y_max]` (inclusive working pixels) of a
    /// `labels.jsonl` sample; None for the Grasp-Anything layout.
    pub fn gt_box(&self, s: &SampleRef) -> Option<[u32; 4]> {
        self.row(s).map(|r| r.bbox)
    }

    pub fn image_path(&self, s: &SampleRef) -> PathBuf {
        if let Some(r) = self.row(s) {
            return self.root.join(&r.image);
        }
        let jpg = self.root.join("image").join(format!("{}.jpg", s.scene));
        if jpg.exists() {
            jpg
        } else {
            self.root.join("image").join(format!("{}.png", s.scene))
        }
    }

    /// All positive grasps of a sample (VCoT scores against every row).
    pub fn grasps(&self, s: &SampleRef) -> Result<Vec<GtGrasp>, DatasetError> {
        if self.jsonl.is_some() {
            let r = self
                .row(s)
                .ok_or_else(|| DatasetError::Bad { path: LABELS_JSONL.into(), msg: format!("no sample `{}`", s.id) })?;
            return Ok(r
                .grasps
                .iter()
                .map(|g| GtGrasp { quality: 1.0, rect: GraspRect::new(g[0], g[1], g[2], g[3], g[4]) })
                .collect());
        }
        let path = self.root.join("grasp_label_positive").join(format!("{}.pt", s.id));
        let t = torchfile::load(&path)?;
        if t.shape.len() != 2 || t.shape[1] != 6 {
            return Err(DatasetError::Bad {
                path: path.display().to_string(),
                msg: format!("labels have shape {:?}, expected N×6", t.shape),
            });
        }
        Ok(t.rows().map(|r| GtGrasp { quality: r[0], rect: GraspRect::new(r[1], r[2], r[3], r[4], r[5]) }).collect())
    }

    /// The object's box from its mask (inclusive pixel extent), when the mask exists.
    pub fn mask_box(&self, s: &SampleRef) -> Result<Option<(usize, usize, usize, usize)>, DatasetError> {
        if self.jsonl.is_some() {
            return Ok(self
                .row(s)
                .map(|r| (r.bbox[0] as usize, r.bbox[1] as usize, r.bbox[2] as usize, r.bbox[3] as usize)));
        }
        let path = self.root.join("mask").join(format!("{}.npy", s.id));
        if !path.exists() {
            return Ok(None);
        }
        let (shape, data) = read_npy_bool(&path)?;
        let (h, w) = (shape[0], shape[1]);
        let (mut x1, mut y1, mut x2, mut y2) = (usize::MAX, usize::MAX, 0, 0);
        for y in 0..h {
            for x in 0..w {
                if data[y * w + x] {
                    x1 = x1.min(x);
                    y1 = y1.min(y);
                    x2 = x2.max(x);
                    y2 = y2.max(y);
                }
            }
        }
        Ok((x1 != usize::MAX).then_some((x1, y1, x2, y2)))
    }
}

/// A 2-D boolean (or uint8) `.npy` array in C order.
fn read_npy_bool(path: &Path) -> Result<(Vec<usize>, Vec<bool>), DatasetError> {
    let p = path.display().to_string();
    let bad = |msg: &str| DatasetError::Bad { path: p.clone(), msg: msg.to_string() };
    let b = std::fs::read(path).map_err(|source| DatasetError::Io { path: path.to_owned(), source })?;
    if b.len() < 10 || &b[..6] != b"\x93NUMPY" {
        return Err(bad("not a .npy file"));
    }
    let (hlen, start) = if b[6] == 1 {
        (u16::from_le_bytes([b[8], b[9]]) as usize, 10)
    } else {
        (u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, 12)
    };
    let header = std::str::from_utf8(b.get(start..start + hlen).ok_or_else(|| bad("truncated header"))?)
        .map_err(|_| bad("bad header"))?;
    if !(header.contains("'|b1'") || header.contains("'|u1'")) {
        return Err(bad("mask dtype is not bool/uint8"));
    }
    if header.contains("'fortran_order': True") {
        return Err(bad("Fortran-order masks are not supported"));
    }
    let shape_txt = header.split("'shape':").nth(1).and_then(|s| s.split(')').next()).ok_or_else(|| bad("no shape"))?;
    let shape: Vec<usize> =
        shape_txt.trim_start_matches([' ', '(']).split(',').filter_map(|s| s.trim().parse().ok()).collect();
    if shape.len() != 2 {
        return Err(bad("mask is not 2-D"));
    }
    let data = b.get(start + hlen..start + hlen + shape[0] * shape[1]).ok_or_else(|| bad("truncated data"))?;
    Ok((shape, data.iter().map(|&x| x != 0).collect()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_with_quotes() {
        assert_eq!(
            csv_fields(r#"ab_1,red cup,"a cup, on a ""table""""#),
            vec!["ab_1", "red cup", r#"a cup, on a "table""#]
        );
        assert_eq!(csv_fields("a_0,apple,"), vec!["a_0", "apple", ""]);
    }

    #[test]
    fn split_errors_name_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.csv");
        std::fs::write(&p, "abc_0,apple,x\nnounderscore,cup,y\n").unwrap();
        let e = read_split(&p).unwrap_err().to_string();
        assert!(e.contains("s.csv:2:") && e.contains("nounderscore"), "{e}");
        std::fs::write(&p, "abc_0,apple,x\n\nabc_1,cutting board,\"board, wood\"\n").unwrap();
        let s = read_split(&p).unwrap();
        assert_eq!(s.len(), 2);
        assert_eq!((s[1].scene.as_str(), s[1].object.as_str()), ("abc", "cutting board"));
    }

    #[test]
    fn labels_jsonl_layout_is_detected_unless_the_folder_is_grasp_anything() {
        let dir = tempfile::tempdir().unwrap();
        let line = r#"{"id":"a_0","image":"images/a.png","object":"red cup","kind":"cup","colour":"red","split":"seen","box":[1,2,30,40],"grasps":[[10,20,30,8,45]],"frame_size":[640,480]}"#;
        std::fs::write(dir.path().join(LABELS_JSONL), format!("{line}\n")).unwrap();
        let ds = Dataset::open(dir.path()).unwrap();
        assert!(ds.has_labels_jsonl());
        let s = ds.jsonl_samples(None);
        assert_eq!((s.len(), s[0].object.as_str()), (1, "red cup"));
        assert_eq!(ds.image_path(&s[0]), dir.path().join("images/a.png"));
        assert_eq!(ds.grasps(&s[0]).unwrap()[0].rect.theta_deg, 45.0);
        assert_eq!(ds.mask_box(&s[0]).unwrap(), Some((1, 2, 30, 40)));
        // A bad line is named by file and line.
        std::fs::write(dir.path().join(LABELS_JSONL), format!("{line}\n{{\"id\": 3}}\n")).unwrap();
        let e = Dataset::open(dir.path()).err().unwrap().to_string();
        assert!(e.contains("labels.jsonl:2:"), "{e}");
        // models/convert_dataset.py's labels.jsonl inside a Grasp-Anything folder: the folder wins.
        std::fs::create_dir(dir.path().join("image")).unwrap();
        std::fs::create_dir(dir.path().join("grasp_label_positive")).unwrap();
        assert!(!Dataset::open(dir.path()).unwrap().has_labels_jsonl());
    }
}
