//! The object catalogue: boxes and bottles, read from a TOML data file.

use std::path::Path;

use serde::Deserialize;
use skill_api::{ObjectShape, ObjectSpec};

/// The catalogue shipped with the host (`cell/data/objects.toml`).
pub const BUILTIN_OBJECTS: &str = include_str!("../data/objects.toml");

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CatalogueFile {
    object: Vec<ObjectEntry>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ObjectEntry {
    name: String,
    shape: String,
    size: [f32; 3],
    mass: f32,
    friction: f32,
    training: bool,
}

/// One object of the catalogue.
#[derive(Clone, Debug, PartialEq)]
pub struct ObjectKind {
    pub spec: ObjectSpec,
    /// Part of the training set (the bottles are not).
    pub training: bool,
}

impl ObjectKind {
    pub fn name(&self) -> &str {
        self.spec.name.as_str()
    }
}

/// All objects the cell knows.
#[derive(Clone, Debug)]
pub struct Catalogue {
    objects: Vec<ObjectKind>,
}

impl Catalogue {
    /// The built-in catalogue.
    pub fn builtin() -> Catalogue {
        Catalogue::parse(BUILTIN_OBJECTS, Path::new("cell/data/objects.toml"))
            .expect("the built-in object catalogue is valid")
    }

    /// Parse a catalogue; `origin` names the file in errors.
    pub fn parse(text: &str, origin: &Path) -> anyhow::Result<Catalogue> {
        let file: CatalogueFile = toml::from_str(text)
            .map_err(|e| anyhow::anyhow!("{}: {}", origin.display(), e.message()))?;
        let mut objects = Vec::new();
        for e in file.object {
            let shape = match e.shape.as_str() {
                "cuboid" => ObjectShape::Cuboid,
                "cylinder" => ObjectShape::Cylinder,
                other => anyhow::bail!(
                    "{}: object `{}` has unknown shape `{other}` (expected cuboid or cylinder)",
                    origin.display(),
                    e.name
                ),
            };
            // Written so that NaN fails every test.
            let bad_size = |s: &f32| !s.is_finite() || *s <= 0.0 || *s >= 1.0;
            if e.size.iter().any(bad_size) || !e.mass.is_finite() || e.mass <= 0.0 {
                anyhow::bail!(
                    "{}: object `{}` needs sizes in (0, 1) m and a positive mass",
                    origin.display(),
                    e.name
                );
            }
            if objects.iter().any(|o: &ObjectKind| o.name() == e.name) {
                anyhow::bail!("{}: object `{}` is listed twice", origin.display(), e.name);
            }
            objects.push(ObjectKind {
                spec: ObjectSpec {
                    name: e.name.as_str().into(),
                    shape,
                    half_extents: e.size.map(|s| s * 0.5),
                    mass: e.mass,
                    friction: e.friction,
                },
                training: e.training,
            });
        }
        Ok(Catalogue { objects })
    }

    pub fn all(&self) -> &[ObjectKind] {
        &self.objects
    }

    /// Look an object up by name, with an error that lists the known names.
    pub fn get(&self, name: &str) -> anyhow::Result<&ObjectKind> {
        self.objects
            .iter()
            .find(|o| o.name() == name)
            .ok_or_else(|| {
                let known: Vec<&str> = self.objects.iter().map(|o| o.name()).collect();
                anyhow::anyhow!("unknown object `{name}` (known: {})", known.join(", "))
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_has_four_training_boxes_and_two_bottles() {
        let c = Catalogue::builtin();
        assert_eq!(c.all().iter().filter(|o| o.training).count(), 4);
        assert_eq!(c.all().iter().filter(|o| !o.training).count(), 2);
        assert!(c.get("long-box").is_ok());
    }

    #[test]
    fn unknown_object_names_the_known_ones() {
        let err = Catalogue::builtin().get("teapot").unwrap_err().to_string();
        assert!(err.contains("teapot") && err.contains("long-box"), "{err}");
    }

    #[test]
    fn bad_shape_is_refused_with_file() {
        let text = "[[object]]\nname='x'\nshape='cone'\nsize=[0.1,0.1,0.1]\nmass=1.0\nfriction=0.5\ntraining=true\n";
        let err = Catalogue::parse(text, Path::new("objs.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("objs.toml") && err.contains("cone"), "{err}");
    }
}
