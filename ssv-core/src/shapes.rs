//! The tensor names and shapes a config implies, read off the model constructors themselves.
//!
//! Building a network through a `ShapeRecorder` runs the real constructors, so the expected
//! names can never drift from the `VarBuilder` paths the networks use. The recorder hands out
//! zero-stride broadcasts of a scalar: nothing of the weights' size is allocated.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Result, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder};

use crate::config::{SConfig, VConfig};
use crate::{SynthesisNet, ViewpointNet};

/// Tensor name -> shape.
pub type ShapeTable = BTreeMap<String, Vec<usize>>;

struct ShapeRecorder {
    seen: Arc<Mutex<ShapeTable>>,
}

impl SimpleBackend for ShapeRecorder {
    fn get(&self, s: Shape, name: &str, _: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        self.seen
            .lock()
            .expect("recorder lock poisoned")
            .insert(name.to_string(), s.dims().to_vec());
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> Result<Tensor> {
        candle_core::bail!("shape recorder cannot provide {name} without a shape")
    }

    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

fn record(build: impl FnOnce(VarBuilder) -> Result<()>) -> Result<ShapeTable> {
    let seen = Arc::new(Mutex::new(ShapeTable::new()));
    let backend: Box<dyn SimpleBackend> = Box::new(ShapeRecorder { seen: seen.clone() });
    build(VarBuilder::from_backend(backend, DType::F32, Device::Cpu))?;
    let table = seen.lock().expect("recorder lock poisoned").clone();
    Ok(table)
}

/// Names (under `prefix.`) and shapes of V's tensors.
pub fn viewpoint_net_shapes(cfg: &VConfig, prefix: &str) -> Result<ShapeTable> {
    record(|vb| ViewpointNet::new(cfg, vb.pp(prefix)).map(drop))
}

/// Names (under `prefix.`) and shapes of S's tensors.
pub fn synthesis_net_shapes(cfg: &SConfig, prefix: &str) -> Result<ShapeTable> {
    record(|vb| SynthesisNet::new(cfg, vb.pp(prefix)).map(drop))
}

/// Number of scalars in a shape table.
pub fn parameter_count(shapes: &ShapeTable) -> usize {
    shapes.values().map(|s| s.iter().product::<usize>()).sum()
}
