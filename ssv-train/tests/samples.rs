//! `write_samples`: S's images at sampled viewpoints as a labeled folder that `calibrate` and
//! `eval` read, reproducible for a seed, with clear errors for a V-only checkpoint and a used
//! folder.

use std::path::Path;

use candle_core::Device;
use ssv_core::ModelConfig;
use ssv_train::labeled::LabeledFolder;
use ssv_train::samples::write_samples;
use ssv_train::{TrainConfig, TrainError, Trainer};

const CPU: Device = Device::Cpu;

/// A run checkpoint of an untrained tiny run whose azimuth is sampled from [-0.5, 0.5] rad.
fn run_checkpoint(dir: &Path) -> (std::path::PathBuf, Trainer) {
    let mut config = TrainConfig {
        batch_size: 4,
        ..TrainConfig::default()
    };
    config.sampling.azimuth = [-0.5, 0.5];
    let trainer = Trainer::new(ModelConfig::tiny(), config, 3, &CPU).unwrap();
    let path = dir.join("ckpt-0.safetensors");
    trainer.checkpoint().unwrap().save(&path).unwrap();
    (path, trainer)
}

#[test]
fn samples_form_a_labeled_folder_within_the_run_ranges() {
    let dir = tempfile::tempdir().unwrap();
    let (model, trainer) = run_checkpoint(dir.path());
    let out = dir.path().join("samples");
    let report = write_samples(&model, 37, 5, &out, &CPU).unwrap();
    assert_eq!((report.images, report.step), (37, 0));

    let folder = LabeledFolder::read(&out).unwrap();
    assert_eq!(folder.len(), 37);
    let limit = 0.5f64.to_degrees() + 1e-9;
    for entry in &folder.images {
        let [a, _, _] = entry.truth.to_deg();
        assert!(a.abs() <= limit, "azimuth {a} outside the run's range");
        let image = image::open(&entry.path).unwrap();
        let r = trainer.model_config().v.resolution as u32;
        assert_eq!((image.width(), image.height()), (r, r));
    }

    // The same seed draws the same viewpoints and images; another seed does not.
    let again = dir.path().join("again");
    write_samples(&model, 37, 5, &again, &CPU).unwrap();
    let read = |d: &Path, f: &str| std::fs::read(d.join(f)).unwrap();
    assert_eq!(read(&out, "labels.csv"), read(&again, "labels.csv"));
    assert_eq!(
        read(&out, "images/00036.png"),
        read(&again, "images/00036.png")
    );
    let other = dir.path().join("other");
    write_samples(&model, 37, 6, &other, &CPU).unwrap();
    assert_ne!(read(&out, "labels.csv"), read(&other, "labels.csv"));
}

#[test]
fn a_v_only_checkpoint_and_a_used_folder_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (model, trainer) = run_checkpoint(dir.path());
    let v_only = dir.path().join("v.safetensors");
    trainer.viewpoint_checkpoint().save(&v_only).unwrap();
    let err = write_samples(&v_only, 4, 0, &dir.path().join("a"), &CPU).unwrap_err();
    assert!(
        matches!(err, TrainError::Run { .. }) && err.to_string().contains("v.safetensors"),
        "{err}"
    );

    let out = dir.path().join("b");
    write_samples(&model, 4, 0, &out, &CPU).unwrap();
    let err = write_samples(&model, 4, 0, &out, &CPU).unwrap_err();
    assert!(err.to_string().contains("labels.csv"), "{err}");
}

/// KID's features of S's images keep no graph of S's forward passes: a kept graph per batch
/// held every batch's activations until the end, 24 GB at 2,000 `mini-16` images.
#[test]
fn kid_features_of_s_hold_no_graph() {
    let dir = tempfile::tempdir().unwrap();
    let (model, _) = run_checkpoint(dir.path());
    let features = ssv_train::kid::KidFeatures::new(&CPU).unwrap();
    let (of_s, resolution) =
        ssv_train::kid::synthesis_features(&features, &model, 60, 1, &CPU).unwrap();
    assert_eq!((of_s.dim(0).unwrap(), resolution), (60, 32));
    assert!(!of_s.track_op(), "the features keep S's graph");
}

/// A refinable model (the run's networks without the optimiser state, as `strip` writes)
/// draws exactly the images of the run checkpoint it came from.
#[test]
fn a_refinable_model_samples_as_its_run_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let (model, _) = run_checkpoint(dir.path());
    let checkpoint = ssv_core::Checkpoint::load(&model, &CPU).unwrap();
    let stripped = ssv_train::refinable::refinable_model(&checkpoint).unwrap();
    let refinable = dir.path().join("refinable.safetensors");
    stripped.save(&refinable).unwrap();
    let (from_run, from_model) = (dir.path().join("run"), dir.path().join("model"));
    write_samples(&model, 9, 2, &from_run, &CPU).unwrap();
    let report = write_samples(&refinable, 9, 2, &from_model, &CPU).unwrap();
    assert_eq!(report.step, 0);
    for file in ["labels.csv", "images/00000.png", "images/00008.png"] {
        let read = |d: &Path| std::fs::read(d.join(file)).unwrap();
        assert_eq!(read(&from_run), read(&from_model), "{file}");
    }
}
