//! Domain B's differences from domain A, each of which a B collection can take back from A
//! (`synth --domain b --as-in-a light,...`): a controlled way to find which of B's
//! differences a method fails on (docs/synthetic-data.md, "One difference at a time").
//!
//! The B style of each image is drawn as usual, so every difference that is not taken back is
//! the image's own B draw; the differences taken back are copied from a domain A style drawn
//! from a stream of its own, the same whichever differences are asked for.

use std::fmt;
use std::str::FromStr;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::{Category, Style};

/// Xored into a collection's seed for the stream of the A styles that differences are taken
/// from, so that it is not the stream of any collection's own images.
const AS_IN_A_SEED: u64 = 0xA5A5_0000_0000_0B0B;

/// One way domain B's heads differ from domain A's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Difference {
    /// The head's geometry, colours and accessories ([`super::Shape`]).
    Head,
    /// The light's direction, colour and strength.
    Light,
    /// The background's colours and texture.
    Background,
    /// The object's size and place in the frame, and the lens.
    Framing,
    /// Blur, noise and JPEG.
    Sensor,
}

impl Difference {
    pub const ALL: [Difference; 5] = [
        Difference::Head,
        Difference::Light,
        Difference::Background,
        Difference::Framing,
        Difference::Sensor,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Difference::Head => "head",
            Difference::Light => "light",
            Difference::Background => "background",
            Difference::Framing => "framing",
            Difference::Sensor => "sensor",
        }
    }
}

impl fmt::Display for Difference {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Difference {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Difference::ALL
            .into_iter()
            .find(|d| d.name() == s)
            .ok_or_else(|| {
                let names: Vec<_> = Difference::ALL.iter().map(|d| d.name()).collect();
                format!("unknown difference {s:?} ({})", names.join(", "))
            })
    }
}

impl Style {
    /// This style with `differences` as domain A draws them for image `index` of a collection
    /// with `seed`; everything else is kept.
    pub fn as_in_a(self, differences: &[Difference], seed: u64, index: u64) -> Style {
        if differences.is_empty() {
            return self;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ AS_IN_A_SEED);
        rng.set_stream(index);
        let a = Style::sample(Category::Head, &mut rng);
        let mut style = self;
        for difference in differences {
            match difference {
                Difference::Head => style.shape = a.shape.clone(),
                Difference::Light => style.lighting = a.lighting,
                Difference::Background => style.background = a.background,
                Difference::Framing => {
                    style.crop_scale = a.crop_scale;
                    style.crop_shift = a.crop_shift;
                    style.lens = a.lens;
                }
                Difference::Sensor => style.sensor = a.sensor,
            }
        }
        style
    }
}
