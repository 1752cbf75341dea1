//! Multiply-accumulate count of V's inference graph (supplementary Table 4; docs/method.md,
//! "Networks"), layer by layer, derived from the [`VConfig`] alone: what `VConfig::macs_per_image`
//! sums, and what the tests check against the network's real tensor shapes.
//!
//! Every convolution and linear layer counts `outputs x inputs-per-output` MACs:
//! `H_out * W_out * C_out * C_in * k * k` for a conv, `out * in` for a linear. Biases,
//! normalisation, activations and pooling are a few operations per element and are left out,
//! as is customary. With `skip_first_block` the released network's effective graph is
//! counted: its second stem on the pooled image, and no first block (see `VConfig`).

use super::VConfig;

/// One layer's MACs per image, named as its tensors are (`blocks.0.conv1`, `azimuth.fc`, ...).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LayerMacs {
    pub name: String,
    pub macs: u64,
}

/// The layers V runs on one image, in order.
pub fn v_layer_macs(cfg: &VConfig) -> Vec<LayerMacs> {
    let mut layers = Vec::new();
    let mut push = |name: String, macs: usize| {
        layers.push(LayerMacs {
            name,
            macs: macs as u64,
        })
    };
    let conv =
        |side: usize, c_in: usize, c_out: usize, k: usize| side * side * c_out * c_in * k * k;

    let r = cfg.resolution;
    let skip = usize::from(cfg.skip_first_block);
    let mut c_in = if cfg.skip_first_block {
        push("stem_skip".into(), conv(r / 2, 3, cfg.block_channels[0], 1));
        cfg.block_channels[0]
    } else {
        push("stem".into(), conv(r, 3, cfg.stem_channels, 1));
        cfg.stem_channels
    };
    for (i, &c_out) in cfg.block_channels.iter().enumerate().skip(skip) {
        let side = r >> i;
        push(format!("blocks.{i}.conv1"), conv(side, c_in, c_out, 3));
        push(format!("blocks.{i}.conv2"), conv(side, c_out, c_out, 3));
        c_in = c_out;
    }
    let f = cfg.final_channels;
    // the minibatch-stddev channel adds one input channel; the 4x4 valid conv has one output
    push("final.conv1".into(), conv(4, c_in + 1, f, 3));
    push("final.conv2".into(), conv(1, f, f, 4));
    push("score".into(), f);
    push("style".into(), f * cfg.style_dim);
    let h = cfg.head_channels;
    for angle in ["azimuth", "elevation", "tilt"] {
        push(format!("{angle}.fc"), f * h);
        push(format!("{angle}.log_ccss"), h * 2);
        push(format!("{angle}.sign"), h * 4);
    }
    layers
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{ModelConfig, PRESETS};
    use crate::shapes::viewpoint_net_shapes;

    /// The tiny preset by hand: 32 px, stem 8, blocks [8, 16, 16] at 32, 16, 8 px, final 16,
    /// heads 16, style 16.
    #[test]
    fn tiny_preset_by_hand() {
        let cfg = ModelConfig::tiny().v;
        let expected: u64 = 32 * 32 * 3 * 8 // stem 1x1
            + 32 * 32 * 8 * 8 * 9 + 32 * 32 * 8 * 8 * 9 // block 0
            + 16 * 16 * 16 * 8 * 9 + 16 * 16 * 16 * 16 * 9 // block 1
            + 8 * 8 * 16 * 16 * 9 * 2 // block 2
            + 4 * 4 * 16 * 17 * 9 // final conv3x3 on 16 + stddev channel
            + 16 * 16 * 16 // final conv4x4 valid -> 1x1
            + 16 + 16 * 16 // score, style
            + 3 * (16 * 16 + 16 * 2 + 16 * 4); // angle heads
        assert_eq!(expected, 2_428_464);
        assert_eq!(cfg.macs_per_image(), expected);
    }

    #[test]
    fn presets_have_the_documented_cost() {
        // V costs about 20-35 GMACs per image: the upper end is the full graph of supplementary
        // Table 4 (whose 128^2 block alone is 14.5), the lower the released one, which skips
        // that block (docs/method.md, "Networks"); small is about 0.24.
        let gmacs = |cfg: &VConfig| cfg.macs_per_image() as f64 * 1e-9;
        let paper = gmacs(&ModelConfig::paper(64).v);
        assert!((35.0..36.0).contains(&paper), "{paper}");
        let official = gmacs(&ModelConfig::preset("official").unwrap().v);
        assert!((20.0..22.5).contains(&official), "{official}");
        let small = gmacs(&ModelConfig::small().v);
        assert!((0.2..0.3).contains(&small), "{small}");
    }

    /// Cross-check against the network's real tensor shapes: a layer's MACs are its weight's
    /// size times the number of output positions, which only depends on where it runs.
    #[test]
    fn every_layer_equals_weight_size_times_output_positions() {
        for name in PRESETS {
            let mut cfg = ModelConfig::preset(name).unwrap().v;
            for skip in [false, true] {
                cfg.skip_first_block = skip;
                let shapes = viewpoint_net_shapes(&cfg, "v").unwrap();
                let layers = v_layer_macs(&cfg);
                let r = cfg.resolution;
                for layer in &layers {
                    let weight = &shapes[&format!("v.{}.weight", layer.name)];
                    let positions = match layer.name.split('.').collect::<Vec<_>>().as_slice() {
                        ["stem"] => r * r,
                        ["stem_skip"] => (r / 2) * (r / 2),
                        ["blocks", i, _] => (r >> i.parse::<usize>().unwrap()).pow(2),
                        ["final", "conv1"] => 16,
                        _ => 1,
                    };
                    let numel: usize = weight.iter().product();
                    assert_eq!(
                        layer.macs,
                        (numel * positions) as u64,
                        "{name} {}",
                        layer.name
                    );
                }
                // every weight but the skipped ones is counted exactly once
                let counted: Vec<String> = layers
                    .iter()
                    .map(|l| format!("v.{}.weight", l.name))
                    .collect();
                let unused = shapes
                    .keys()
                    .filter(|k| k.ends_with(".weight") && !counted.contains(k))
                    .count();
                let expected_unused = if skip { 3 } else { 0 }; // stem, blocks.0.conv{1,2}
                assert_eq!(unused, expected_unused, "{name} skip={skip}");
            }
        }
    }
}
