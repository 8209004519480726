//! A model part's tensors as plain numbers: read from its safetensors file (or handed over
//! by a trainer that holds them), taken by name and shape as the architecture asks for them,
//! and fingerprinted.
//!
//! Every tensor is taken with the shape the model's config gives it, and a part must be used
//! up: a file made for another architecture is refused with the tensor that does not fit,
//! never read out of bounds later.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::file::{CheckpointError, err, first_line};

/// One tensor's shape and its values, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
}

/// The tensors of one part of a model (`backbone`, `progress`, a head), by name.
#[derive(Clone, Debug)]
pub struct Weights {
    /// Where they came from, for the errors.
    file: PathBuf,
    tensors: BTreeMap<String, Tensor>,
}

impl Weights {
    /// `file`'s tensors, which must all be 32-bit floats.
    pub fn read(file: &Path) -> Result<Weights, CheckpointError> {
        let corrupt = |e: &dyn std::fmt::Display| {
            err(
                file,
                format!(
                    "truncated or corrupt safetensors file ({})",
                    first_line(&e.to_string())
                ),
            )
        };
        let bytes = std::fs::read(file).map_err(|e| err(file, format!("cannot read ({e})")))?;
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| corrupt(&e))?;
        let mut tensors = BTreeMap::new();
        for (name, view) in st.iter() {
            if view.dtype() != safetensors::Dtype::F32 {
                return Err(err(
                    file,
                    format!("tensor `{name}` is {:?}, not F32", view.dtype()),
                ));
            }
            let values = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            let tensor = Tensor {
                shape: view.shape().to_vec(),
                values,
            };
            tensors.insert(name.to_string(), tensor);
        }
        Ok(Weights {
            file: file.to_path_buf(),
            tensors,
        })
    }

    /// The file they came from (or are named after).
    pub fn file(&self) -> &Path {
        &self.file
    }

    /// Tensors held in memory (a model being trained), named as its file would name them.
    pub fn of(
        file: impl Into<PathBuf>,
        tensors: impl IntoIterator<Item = (String, Tensor)>,
    ) -> Weights {
        Weights {
            file: file.into(),
            tensors: tensors.into_iter().collect(),
        }
    }

    /// A 64-bit FNV-1a fingerprint of the tensors: names (in order), shapes (as `i64`) and
    /// values. A head records its backbone's, so that it is never run on another.
    pub fn fingerprint(&self) -> String {
        fingerprint(self.tensors.iter().map(|(n, t)| (n.as_str(), t)))
    }

    /// The tensor `name`, which must have `shape`; it is then used up.
    pub fn take(&mut self, name: &str, shape: &[usize]) -> Result<Vec<f32>, CheckpointError> {
        let Some(t) = self.tensors.remove(name) else {
            return Err(err(&self.file, format!("missing tensors: [\"{name}\"]")));
        };
        if t.shape != shape {
            return Err(err(
                &self.file,
                format!(
                    "tensor `{name}` has shape {:?}, the architecture needs {shape:?}",
                    t.shape
                ),
            ));
        }
        Ok(t.values)
    }

    /// Check that every tensor was taken: one left over is not of this architecture.
    pub fn finish(self) -> Result<(), CheckpointError> {
        match self.tensors.keys().next() {
            Some(name) => Err(err(
                &self.file,
                format!("unexpected tensor `{name}` (not in this architecture)"),
            )),
            None => Ok(()),
        }
    }
}

/// [`Weights::fingerprint`] of named tensors, sorted by name.
pub fn fingerprint<'t>(tensors: impl IntoIterator<Item = (&'t str, &'t Tensor)>) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    };
    for (name, t) in tensors {
        eat(name.as_bytes());
        for &s in &t.shape {
            eat(&(s as i64).to_le_bytes());
        }
        for v in &t.values {
            eat(&v.to_le_bytes());
        }
    }
    format!("{h:016x}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn two() -> Weights {
        let t = |shape: Vec<usize>| Tensor {
            values: vec![0.5; shape.iter().product()],
            shape,
        };
        Weights::of(
            "part.safetensors",
            [
                ("a".to_string(), t(vec![2, 3])),
                ("b".to_string(), t(vec![4])),
            ],
        )
    }

    #[test]
    fn a_part_is_taken_by_name_and_shape_and_must_be_used_up() {
        let mut w = two();
        assert_eq!(w.take("a", &[2, 3]).unwrap().len(), 6);
        let e = w.clone().take("b", &[5]).unwrap_err().to_string();
        assert!(e.contains("`b` has shape [4]") && e.contains("[5]"), "{e}");
        let e = w.clone().take("c", &[1]).unwrap_err().to_string();
        assert!(e.contains("part.safetensors") && e.contains("\"c\""), "{e}");
        let e = w.clone().finish().unwrap_err().to_string();
        assert!(e.contains("unexpected tensor `b`"), "{e}");
        w.take("b", &[4]).unwrap();
        w.finish().unwrap();
    }

    #[test]
    fn the_fingerprint_sees_names_shapes_and_values() {
        let base = two().fingerprint();
        let mut renamed = two();
        let a = renamed.tensors.remove("a").unwrap();
        renamed.tensors.insert("z".into(), a);
        assert_ne!(renamed.fingerprint(), base);
        let mut changed = two();
        changed.tensors.get_mut("b").unwrap().values[3] = 0.25;
        assert_ne!(changed.fingerprint(), base);
        assert_eq!(two().fingerprint(), base);
    }
}
