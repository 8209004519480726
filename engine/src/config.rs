//! Architecture and observation settings, saved in `model.toml`.

use serde::{Deserialize, Serialize};

/// The fixed vocabulary of goal instructions. Index 0 pads.
pub const VOCAB: &[&str] = &[
    "<pad>", "<unk>", "pack", "the", "object", "into", "top", "bottom", "left", "right", "corner",
    "place", "put", "in",
];

/// Numbers of the object-cloud summary without edges (`backbone::layers::object_cloud`).
pub const CLOUD_FEATURES: i64 = 11;
/// Numbers the object-cloud summary adds with edges.
pub const CLOUD_EDGE_FEATURES: i64 = 8;
/// A goal image's mask is pooled in squares of this many pixels a side.
pub const GOAL_POOL: i64 = 12;
/// The class id of the goal patch in a goal image.
pub const GOAL_CLASS: i64 = 3;

/// What the model is built from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Token width.
    pub dim: i64,
    pub layers: i64,
    pub heads: i64,
    /// MLP hidden width as a multiple of `dim`.
    pub mlp_ratio: i64,
    pub readouts: i64,
    /// Camera image size (height, width); each image has 2 raw channels (height, class).
    pub image_height: i64,
    pub image_width: i64,
    /// Conv stem widths.
    pub stem_channels: [i64; 2],
    pub proprio_dim: i64,
    /// Instruction length in tokens (padded).
    pub goal_tokens: i64,
    /// Actions per chunk and numbers per action.
    pub chunk_len: i64,
    pub action_dim: i64,
    /// The object-cloud token also carries where the object's pixels end on each image
    /// axis (see `layers::object_cloud`). Models saved before it existed have none.
    #[serde(default)]
    pub cloud_edges: bool,
    /// The goal can be given as a goal image (the packing tote with the goal corner
    /// marked) as well as an instruction: one more task token, read from the image's goal
    /// mask (see `layers::goal_features`). Models saved before it existed have none.
    #[serde(default)]
    pub goal_image: bool,
}

/// A convolution's output length: input `n`, kernel `k`, stride `s`, padding `p`.
fn conv_out(n: i64, k: i64, s: i64, p: i64) -> i64 {
    (n + 2 * p - k) / s + 1
}

impl ModelConfig {
    /// The default: small enough to train on two CPU cores in minutes.
    pub fn small() -> ModelConfig {
        ModelConfig {
            dim: 64,
            layers: 2,
            heads: 4,
            mlp_ratio: 2,
            readouts: 4,
            image_height: 48,
            image_width: 60,
            stem_channels: [24, 48],
            proprio_dim: 8,
            goal_tokens: 8,
            chunk_len: 50,
            action_dim: 7,
            cloud_edges: true,
            goal_image: true,
        }
    }

    /// Numbers in each camera's object-cloud summary.
    pub fn cloud_features(&self) -> i64 {
        CLOUD_FEATURES
            + if self.cloud_edges {
                CLOUD_EDGE_FEATURES
            } else {
                0
            }
    }

    /// Patch grid `(rows, cols)` the stem turns one image into.
    pub fn patch_grid(&self) -> (i64, i64) {
        let (h, w) = self.mid_grid();
        (conv_out(h, 3, 3, 0), conv_out(w, 3, 3, 0))
    }

    /// The stem's mid-level feature maps `(rows, cols)`, after its first two convolutions.
    pub fn mid_grid(&self) -> (i64, i64) {
        let mid = |n| conv_out(conv_out(n, 5, 2, 2), 3, 2, 1);
        (mid(self.image_height), mid(self.image_width))
    }

    /// Numbers the goal-image features (`backbone::layers::goal_features`) make of a goal image.
    pub fn goal_features(&self) -> i64 {
        let pool = GOAL_POOL;
        (self.image_height / pool) * (self.image_width / pool)
    }

    /// Width of an action head's hidden layer.
    pub fn head_hidden(&self) -> i64 {
        self.mlp_ratio * 2 * self.dim
    }

    pub fn patches(&self) -> i64 {
        let (h, w) = self.patch_grid();
        h * w
    }

    /// Token layout: `[instruction, goal image | pick patches, pack patches, proprio |
    /// readouts]`.
    pub fn task_tokens(&self) -> i64 {
        self.goal_tokens + self.goal_image as i64
    }

    /// Per camera its patches, a keypoint token and an object-cloud token, then one proprio
    /// token.
    pub fn obs_tokens(&self) -> i64 {
        2 * (self.patches() + 2) + 1
    }

    pub fn total_tokens(&self) -> i64 {
        self.task_tokens() + self.obs_tokens() + self.readouts
    }

    /// Check the numbers fit together.
    pub fn validate(&self) -> Result<(), String> {
        if self.dim <= 0 || self.heads <= 0 || self.dim % self.heads != 0 {
            return Err(format!(
                "dim {} must be a positive multiple of heads {}",
                self.dim, self.heads
            ));
        }
        if self.layers <= 0 || self.readouts <= 0 || self.chunk_len <= 0 || self.action_dim <= 0 {
            return Err("layers, readouts, chunk_len and action_dim must be positive".into());
        }
        if self.patches() <= 0 {
            return Err(format!(
                "images of {}x{} are too small for the stem",
                self.image_height, self.image_width
            ));
        }
        Ok(())
    }
}

/// Turn an instruction into token ids, padded or cut to `len`.
pub fn tokenize(instruction: &str, len: usize) -> Vec<i64> {
    let mut ids: Vec<i64> = instruction
        .split_whitespace()
        .map(|w| {
            let w = w.to_ascii_lowercase();
            VOCAB.iter().position(|v| *v == w).unwrap_or(1) as i64
        })
        .collect();
    ids.resize(len, 0);
    ids
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_config_tokens() {
        let c = ModelConfig::small();
        assert_eq!(c.patch_grid(), (4, 5));
        assert_eq!(c.total_tokens(), 8 + 1 + 45 + 4);
        assert!(c.validate().is_ok());
    }

    #[test]
    fn instructions_tokenize_with_padding_and_unknowns() {
        let ids = tokenize("pack the object into the top left corner", 10);
        assert_eq!(&ids[..8], &[2, 3, 4, 5, 3, 6, 8, 10]);
        assert_eq!(&ids[8..], &[0, 0]);
        assert_eq!(tokenize("juggle", 2), vec![1, 0]);
    }
}
