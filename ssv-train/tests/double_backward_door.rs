//! A library caller that sets nothing up: `Trainer::new` opens the door to gradients of
//! gradients (`ssv_core::double_backward`), after which the gradient penalty's weight gradients
//! on the caller's thread, whose own backward passes drop their graphs, equal those of a thread
//! that keeps every graph. One test in its own binary: it starts from a process environment
//! without candle's variable, which no other test may have set up meanwhile.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use ssv_core::{ModelConfig, ViewpointNet};
use ssv_train::{losses, TrainConfig, Trainer};

const CPU: Device = Device::Cpu;

/// Every weight gradient of the penalty, and whether the gradients kept their graph (were not
/// detached by the backward pass that computed them).
fn penalty_gradients(vars: &VarMap, v: &ViewpointNet) -> (BTreeMap<String, Vec<f64>>, bool) {
    let real = Tensor::ones((2, 3, 32, 32), DType::F64, &CPU).unwrap();
    let fake = (Tensor::arange(0f64, (2 * 3 * 32 * 32) as f64, &CPU).unwrap() * 1e-4)
        .unwrap()
        .sin()
        .unwrap()
        .reshape((2, 3, 32, 32))
        .unwrap();
    let eps = Tensor::new(&[0.25f64, 0.6], &CPU).unwrap();
    let grads = losses::gradient_penalty(v, &real, &fake, &eps)
        .unwrap()
        .backward()
        .unwrap();
    let data = vars.data().lock().unwrap();
    let mut out = BTreeMap::new();
    let mut keeps_graph = false;
    for (name, var) in data.iter() {
        if let Some(g) = grads.get(var.as_tensor()) {
            keeps_graph |= g.track_op();
            out.insert(name.clone(), g.flatten_all().unwrap().to_vec1().unwrap());
        }
    }
    (out, keeps_graph)
}

#[test]
fn a_trainer_sets_up_exact_penalty_gradients_for_a_caller_that_set_nothing() {
    std::env::remove_var("CANDLE_GRAD_DO_NOT_DETACH");
    Trainer::new(ModelConfig::tiny(), TrainConfig::default(), 0, &CPU).unwrap();
    assert_eq!(
        std::env::var("CANDLE_GRAD_DO_NOT_DETACH").as_deref(),
        Ok("1")
    );

    let vars = VarMap::new();
    let v = ViewpointNet::new(
        &ModelConfig::tiny().v,
        VarBuilder::from_varmap(&vars, DType::F64, &CPU),
    )
    .unwrap();
    let (detached, d_graph) = penalty_gradients(&vars, &v);
    // A fresh thread reads the variable set: every backward there keeps its graph.
    let (reference, r_graph) =
        std::thread::scope(|s| s.spawn(|| penalty_gradients(&vars, &v)).join().unwrap());
    assert!(
        !d_graph,
        "the caller's own backward kept its graph (memory)"
    );
    assert!(r_graph, "the reference thread's backward detached");
    assert_eq!(
        detached.keys().collect::<Vec<_>>(),
        reference.keys().collect::<Vec<_>>()
    );
    assert!(detached.contains_key("stem.weight") && detached.contains_key("score.weight"));
    for (name, d) in &detached {
        for (a, b) in d.iter().zip(&reference[name]) {
            assert!(
                (a - b).abs() <= 1e-12 * (1.0 + b.abs()),
                "{name}: {a} vs {b}"
            );
        }
    }
}
