//! Network sizes (supplementary Tables 4 and 5) and the named presets.
//!
//! Every size lives here, so a checkpoint's metadata (the whole [`ModelConfig`] as JSON) is
//! enough to rebuild its networks.

pub mod macs;

use serde::{Deserialize, Serialize};

/// Sizes of the viewpoint network V (supplementary Table 4; docs/method.md, "Networks").
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct VConfig {
    /// Input side in pixels; `resolution / 2^blocks.len()` must be 4.
    pub resolution: usize,
    /// Output channels of the 1x1 `from_rgb` stem.
    pub stem_channels: usize,
    /// Output channels of each [conv3x3, IN, LReLU] x 2 block; block `i` runs at
    /// `resolution / 2^i` and is followed by a x0.5 downsample.
    pub block_channels: Vec<usize>,
    /// Channels of the final 4x4 block and of the backbone's output vector.
    pub final_channels: usize,
    /// Hidden width of each angle head.
    pub head_channels: usize,
    /// Total style size predicted by V (both halves, z3 and z2).
    pub style_dim: usize,
    /// The released network's forward pass discards its first block's output and restarts
    /// from a second 1x1 stem (`stem_skip`, 3 -> `block_channels[0]`) applied to the input
    /// (docs/method.md, "Networks"). The first block's tensors are still part of the checkpoint.
    #[serde(default)]
    pub skip_first_block: bool,
}

impl VConfig {
    /// Multiply-accumulates per image of the inference graph (convolutions and linears; the
    /// normalisations and activations are O(activations) and not counted). With
    /// `skip_first_block` the skipped block is not computed and the stem runs on the pooled image.
    pub fn macs_per_image(&self) -> u64 {
        macs::v_layer_macs(self).iter().map(|l| l.macs).sum()
    }
}

/// Sizes of the synthesis network S (supplementary Table 5; docs/method.md, "Networks").
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SConfig {
    /// Size of each style half (z3 and z2); the style code is `2 * style_half`.
    pub style_half: usize,
    /// Depth of the shared mapping MLP.
    pub mapping_layers: usize,
    /// Channels of each styled 3D block, the first at 4^3 on the learned constant (which has
    /// `blocks3d[0]` channels), each next one after a trilinear x2 upsampling.
    pub blocks3d: Vec<usize>,
    /// Unstyled 3D convs after the rotation.
    pub post_rotation: Vec<usize>,
    /// Channels of the projection unit (1x1 conv + PReLU on depth folded into channels).
    pub projection_channels: usize,
    /// Channels of each styled 2D block, the first at the volume's resolution, each next one
    /// after a bilinear x2 upsampling.
    pub blocks2d: Vec<usize>,
    /// S lights its images itself (docs/method.md, "Shading"): its last layer draws an albedo
    /// and a depth map, and a light given by the 2D style shades them in the camera's frame,
    /// so that a collection's lighting need not turn with the head.
    #[serde(default)]
    pub shading: bool,
}

impl SConfig {
    /// Channels of S's last layer: RGB, and with [`Self::shading`] the depth map.
    pub fn output_channels(&self) -> usize {
        if self.shading {
            4
        } else {
            3
        }
    }

    /// Side of the 3D feature volume that is rotated.
    pub fn volume_size(&self) -> usize {
        4 << (self.blocks3d.len() - 1)
    }

    /// Side of the synthesized images.
    pub fn resolution(&self) -> usize {
        self.volume_size() << (self.blocks2d.len() - 1)
    }

    pub fn style_dim(&self) -> usize {
        2 * self.style_half
    }

    /// Multiply-accumulates per image (convolutions and linears, AdaIN's style linears
    /// included; the trilinear resampling and normalisations are not counted).
    pub fn macs_per_image(&self) -> u64 {
        let half = self.style_half as u64;
        let adain = |c: usize| 2 * 2 * c as u64 * half;
        let mut macs = 2 * self.mapping_layers as u64 * half * half;
        let mut in_c: Option<u64> = None;
        for (i, &c) in self.blocks3d.iter().enumerate() {
            let (c, vox) = (c as u64, (4u64 << i).pow(3));
            macs += in_c.map_or(0, |i| vox * 27 * i * c) + vox * 27 * c * c + adain(c as usize);
            in_c = Some(c);
        }
        let vol = self.volume_size() as u64;
        let mut c = in_c.expect("validated non-empty");
        for &o in &self.post_rotation {
            macs += vol.pow(3) * 27 * c * o as u64;
            c = o as u64;
        }
        let p = self.projection_channels as u64;
        macs += vol * vol * c * vol * p;
        let mut in_c = p;
        for (i, &o) in self.blocks2d.iter().enumerate() {
            let (o, side) = (o as u64, vol << i);
            macs += side * side * 9 * (in_c * o + o * o) + adain(o as usize);
            in_c = o;
        }
        let r = self.resolution() as u64;
        let light = if self.shading { 3 * half } else { 0 };
        macs + r * r * in_c * self.output_channels() as u64 + light
    }
}

/// Both networks of one model; `s` is absent for a checkpoint that holds V alone.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Preset name this config came from (informational; the sizes are authoritative).
    pub preset: String,
    pub v: VConfig,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub s: Option<SConfig>,
}

/// The named presets.
pub const PRESETS: [&str; 9] = [
    "paper",
    "paper-car",
    "official",
    "small",
    "mini",
    "mini-16",
    "mini-16-wide",
    "mini-16-lit",
    "tiny",
];

impl ModelConfig {
    /// Looks a preset up by name.
    pub fn preset(name: &str) -> Option<Self> {
        Some(match name {
            "paper" => Self::paper(64),
            "paper-car" => Self {
                preset: name.into(),
                ..Self::paper(100)
            },
            "official" => {
                let mut cfg = Self::paper(64);
                cfg.preset = name.into();
                cfg.v.skip_first_block = true;
                cfg
            }
            "small" => Self::small(),
            "mini" => Self::mini(),
            "mini-16" => Self::mini_16(),
            "mini-16-wide" => Self::mini_16_wide(),
            "mini-16-lit" => Self::mini_16_lit(),
            "tiny" => Self::tiny(),
            _ => return None,
        })
    }

    /// Supplementary Tables 4 and 5 at 128 px with the released code's channel counts
    /// (docs/method.md, "Networks"); `style_half` is 64 for faces and 100 for the other categories.
    pub fn paper(style_half: usize) -> Self {
        Self {
            preset: "paper".into(),
            v: VConfig {
                resolution: 128,
                stem_channels: 128,
                block_channels: vec![256, 512, 512, 512, 512],
                final_channels: 512,
                head_channels: 256,
                style_dim: 2 * style_half,
                skip_first_block: false,
            },
            s: Some(SConfig {
                style_half,
                mapping_layers: 8,
                blocks3d: vec![512, 512, 256],
                post_rotation: vec![128, 128, 64, 64],
                projection_channels: 1024,
                blocks2d: vec![512, 512, 256, 128],
                shading: false,
            }),
        }
    }

    /// CPU real-time preset: the same structure at 64 px with 8-16x fewer channels
    /// (V about 0.24 GMACs per image).
    pub fn small() -> Self {
        Self {
            preset: "small".into(),
            v: VConfig {
                resolution: 64,
                stem_channels: 32,
                block_channels: vec![32, 64, 128, 256],
                final_channels: 256,
                head_channels: 128,
                style_dim: 64,
                skip_first_block: false,
            },
            s: Some(SConfig {
                style_half: 32,
                mapping_layers: 4,
                // Narrow at 16^3, where a 3D conv costs 4096 positions x 27 taps: S is
                // about 1.2 GMACs, so a CPU training step is not all S.
                blocks3d: vec![128, 64, 32],
                post_rotation: vec![32, 32, 16, 16],
                projection_channels: 256,
                blocks2d: vec![128, 64, 32],
                shading: false,
            }),
        }
    }

    /// CPU training preset of the reproduction (`scripts/reproduce.sh`): 32 px and narrow, so
    /// that an SSV iteration takes a fraction of a second on 2 cores and a 25-minute run does
    /// thousands of steps.
    pub fn mini() -> Self {
        Self {
            preset: "mini".into(),
            v: VConfig {
                resolution: 32,
                stem_channels: 16,
                block_channels: vec![32, 64, 128],
                final_channels: 128,
                head_channels: 64,
                style_dim: 32,
                skip_first_block: false,
            },
            s: Some(SConfig {
                style_half: 16,
                mapping_layers: 4,
                blocks3d: vec![64, 32],
                post_rotation: vec![32, 16],
                projection_channels: 128,
                blocks2d: vec![64, 32, 16],
                shading: false,
            }),
        }
    }

    /// `mini` with S's volume rotated at 16^3 rather than 8^3 (narrow there, so S costs about
    /// 1.7x `mini`'s): a finer grid to turn the head in.
    pub fn mini_16() -> Self {
        let mini = Self::mini();
        let s = mini.s.expect("mini has an S");
        Self {
            preset: "mini-16".into(),
            s: Some(SConfig {
                blocks3d: vec![64, 32, 8],
                post_rotation: vec![8, 8],
                blocks2d: vec![64, 32],
                ..s
            }),
            ..mini
        }
    }

    /// `mini-16`'s V with a wider S (more channels in the rotated volume and in the 2D
    /// blocks that draw hair and skin): S about 1.6x `mini-16`'s, V+S under 1.5x, for S's
    /// realism at the same V.
    pub fn mini_16_wide() -> Self {
        let mini_16 = Self::mini_16();
        let s = mini_16.s.expect("mini-16 has an S");
        Self {
            preset: "mini-16-wide".into(),
            s: Some(SConfig {
                blocks3d: vec![64, 32, 12],
                post_rotation: vec![12, 12],
                blocks2d: vec![96, 48],
                ..s
            }),
            ..mini_16
        }
    }

    /// `mini-16` with S lighting its images itself ([`SConfig::shading`]), for collections
    /// lit from varied directions.
    pub fn mini_16_lit() -> Self {
        let mini_16 = Self::mini_16();
        let s = mini_16.s.expect("mini-16 has an S");
        Self {
            preset: "mini-16-lit".into(),
            s: Some(SConfig { shading: true, ..s }),
            ..mini_16
        }
    }

    /// For tests: 32 px, a handful of channels, an 8^3 volume; trains in seconds.
    pub fn tiny() -> Self {
        Self {
            preset: "tiny".into(),
            v: VConfig {
                resolution: 32,
                stem_channels: 8,
                block_channels: vec![8, 16, 16],
                final_channels: 16,
                head_channels: 16,
                style_dim: 16,
                skip_first_block: false,
            },
            s: Some(SConfig {
                style_half: 8,
                mapping_layers: 2,
                blocks3d: vec![16, 8],
                post_rotation: vec![8, 8],
                projection_channels: 32,
                blocks2d: vec![16, 8, 8],
                shading: false,
            }),
        }
    }

    /// Checks that the sizes describe buildable networks.
    pub fn validate(&self) -> Result<(), String> {
        let v = &self.v;
        if v.block_channels.is_empty() {
            return Err("v.block_channels is empty".into());
        }
        if v.resolution >> v.block_channels.len() != 4 || !v.resolution.is_power_of_two() {
            return Err(format!(
                "v.resolution {} with {} blocks does not end at 4x4 (need resolution = 4 * 2^blocks)",
                v.resolution,
                v.block_channels.len()
            ));
        }
        let sizes = [
            v.stem_channels,
            v.final_channels,
            v.head_channels,
            v.style_dim,
        ];
        if sizes.contains(&0) || v.block_channels.contains(&0) {
            return Err("v has a zero size".into());
        }
        if let Some(s) = &self.s {
            if s.blocks3d.is_empty() || s.blocks2d.is_empty() || s.post_rotation.is_empty() {
                return Err("s.blocks3d, s.post_rotation and s.blocks2d must be non-empty".into());
            }
            if s.style_dim() != v.style_dim {
                return Err(format!(
                    "S's style size {} differs from V's {}",
                    s.style_dim(),
                    v.style_dim
                ));
            }
            if s.resolution() != v.resolution {
                return Err(format!(
                    "S synthesizes {} px images but V reads {} px",
                    s.resolution(),
                    v.resolution
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_round_trip_through_json() {
        for name in PRESETS {
            let cfg = ModelConfig::preset(name).unwrap();
            cfg.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
            let json = serde_json::to_string(&cfg).unwrap();
            assert_eq!(serde_json::from_str::<ModelConfig>(&json).unwrap(), cfg);
        }
        assert!(ModelConfig::preset("nope").is_none());
    }

    #[test]
    fn mac_counts_match_hand_computed_values() {
        // The released V (docs/method.md, "Networks": about 21 GMACs): 3->256 on the pooled
        // 64^2 image, 3x3 convs 256->512 and 512->512 at 64^2, 512->512 pairs at 32^2, 16^2
        // and 8^2, 513->512 3x3 and 512->512 4x4 at 4^2, heads.
        let v = ModelConfig::preset("official").unwrap().v;
        let conv = |side: u64, i: u64, o: u64| side * side * 9 * i * o;
        let expected = 64 * 64 * 3 * 256
            + conv(64, 256, 512)
            + conv(64, 512, 512)
            + 2 * (conv(32, 512, 512) + conv(16, 512, 512) + conv(8, 512, 512))
            + conv(4, 513, 512)
            + 16 * 512 * 512
            + 512 * 129
            + 3 * (512 * 256 + 256 * 6);
        assert_eq!(v.macs_per_image(), expected);
        assert!((20.0e9..22.0e9).contains(&(expected as f64)));
        // The paper layout also computes the 128^2 block (+14.5 GMACs).
        let paper = ModelConfig::paper(64).v.macs_per_image() as f64;
        assert!((34.0e9..36.0e9).contains(&paper), "{paper}");

        let tiny = ModelConfig::tiny();
        let s = tiny.s.unwrap();
        let mapping = 2 * 2 * 8 * 8;
        let adain = |c: u64| 2 * 2 * c * 8;
        let s3 = 64 * 27 * 16 * 16 + adain(16) + 512 * 27 * (16 * 8 + 8 * 8) + adain(8);
        let post = 512 * 27 * (8 * 8 + 8 * 8);
        let proj = 64 * 64 * 32;
        let s2 = 64 * 9 * (32 * 16 + 16 * 16)
            + adain(16)
            + 256 * 9 * (16 * 8 + 8 * 8)
            + adain(8)
            + 1024 * 9 * (8 * 8 + 8 * 8)
            + adain(8);
        assert_eq!(
            s.macs_per_image(),
            mapping + s3 + post + proj + s2 + 1024 * 8 * 3
        );
    }

    #[test]
    fn validate_rejects_inconsistent_sizes() {
        let mut cfg = ModelConfig::tiny();
        cfg.v.resolution = 64;
        assert!(cfg.validate().is_err());
        let mut cfg = ModelConfig::tiny();
        cfg.v.style_dim = 10;
        assert!(cfg.validate().unwrap_err().contains("style"));
    }
}
