//! A contact sheet of synthetic renders, for looking at the generator:
//! `cargo run --release -p ssv-train --example synth_sheet -- head 64 0 sheet.png [VIEWS]`
//! draws images 0..16 of the seed in a 4 x 4 grid; with `VIEWS` (`a,e,t;a,e,t;...` in degrees)
//! each row is one style at those viewpoints instead. `head:b` draws domain B's heads.

use image::RgbImage;
use ssv_core::Viewpoint;
use ssv_train::synth::{render, sample_in, Category, Domain};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [category, size, seed, out, rest @ ..] = &args[..] else {
        return Err("usage: synth_sheet CATEGORY[:DOMAIN] SIZE SEED OUT.png [VIEWS]".into());
    };
    let (category, domain) = category.split_once(':').unwrap_or((category, "a"));
    let (category, domain): (Category, Domain) = (category.parse()?, domain.parse()?);
    let (size, seed): (u32, u64) = (size.parse()?, seed.parse()?);
    let views: Vec<Viewpoint> = match rest.first() {
        Some(list) => list
            .split(';')
            .map(|v| {
                let d: Vec<f64> = v
                    .split(',')
                    .map(|x| x.trim().parse())
                    .collect::<Result<_, _>>()?;
                Ok::<_, std::num::ParseFloatError>(Viewpoint::from_deg(d[0], d[1], d[2]))
            })
            .collect::<Result<_, _>>()?,
        None => Vec::new(),
    };
    let (cols, rows) = if views.is_empty() {
        (4, 4)
    } else {
        (views.len() as u32, 4)
    };
    let mut sheet = RgbImage::new(cols * size, rows * size);
    for r in 0..rows {
        for c in 0..cols {
            let index = if views.is_empty() { r * cols + c } else { r };
            let (sampled, style) = sample_in(category, domain, seed, index as u64);
            let viewpoint = views.get(c as usize).copied().unwrap_or(sampled);
            let tile = render(&style, &viewpoint, size);
            image::imageops::replace(&mut sheet, &tile, (c * size) as i64, (r * size) as i64);
        }
    }
    sheet.save(out)?;
    Ok(())
}
