//! The loader refuses a missing, unknown, mis-shaped, mis-typed or non-finite tensor by name,
//! ignores upstream leftovers, and reads the config from metadata or an explicit preset.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};
use topodiffuser::weights::{TensorFile, WeightSource, META_CONFIG};
use topodiffuser::{model, Error, ModelConfig};

/// The golden small_a config: tiny, so every case builds in milliseconds.
fn config() -> ModelConfig {
    let f = TensorFile::open(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/golden_small_a_10.safetensors")).unwrap();
    f.config(None).unwrap()
}

/// A complete weights file for `cfg`, edited by `edit` (name → (dtype, shape, bytes)).
fn weights_file(cfg: &ModelConfig, meta: bool, edit: impl FnOnce(&mut Vec<(String, Dtype, Vec<usize>, Vec<u8>)>)) -> TensorFile {
    let src = WeightSource::init(5);
    model::build(cfg, &src).unwrap();
    let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> =
        src.drawn().into_iter().map(|(n, s, d)| (n, Dtype::F32, s, bytemuck::cast_slice(&d).to_vec())).collect();
    edit(&mut tensors);
    let views: Vec<(String, TensorView)> =
        tensors.iter().map(|(n, dt, s, b)| (n.clone(), TensorView::new(*dt, s.clone(), b).unwrap())).collect();
    let metadata = meta.then(|| HashMap::from([(META_CONFIG.to_string(), cfg.to_json())]));
    let bytes = safetensors::serialize(views, metadata).unwrap();
    TensorFile::from_bytes(Path::new("edited.safetensors"), &bytes).unwrap()
}

fn load(cfg: &ModelConfig, f: TensorFile) -> Result<(), Error> {
    model::build(cfg, &WeightSource::file(f)).map(|_| ())
}

/// Asserts a tensor error naming `tensor` whose message contains `what`.
fn refused(r: Result<(), Error>, tensor: &str, what: &str) {
    let msg = r.expect_err("should be refused").to_string();
    assert!(msg.contains("edited.safetensors") && msg.contains(&format!("`{tensor}`")) && msg.contains(what), "{msg}");
}

const CONV1: &str = "backbone.conv1.weight";

#[test]
fn a_complete_file_loads() {
    let cfg = config();
    load(&cfg, weights_file(&cfg, true, |_| {})).unwrap();
}

#[test]
fn missing_tensor_is_named() {
    let cfg = config();
    let f = weights_file(&cfg, true, |t| t.retain(|(n, ..)| n != "header.road_head.bias"));
    refused(load(&cfg, f), "header.road_head.bias", "missing");
}

#[test]
fn unknown_tensor_is_named_but_upstream_leftovers_are_ignored() {
    let cfg = config();
    let f = weights_file(&cfg, true, |t| t.push(("backbone.conv9.weight".into(), Dtype::F32, vec![2], vec![0; 8])));
    refused(load(&cfg, f), "backbone.conv9.weight", "unknown");
    // Keys from spec/upstream_unused.tsv (heatmap head, conv5, training step) are fine.
    let f = weights_file(&cfg, true, |t| {
        t.push(("header.conv5.bias".into(), Dtype::F32, vec![8], vec![0; 32]));
        t.push(("global_step".into(), Dtype::I64, vec![1], vec![0; 8]));
        t.push(("backbone.bn1.num_batches_tracked".into(), Dtype::I64, vec![], vec![0; 8]));
    });
    load(&cfg, f).unwrap();
}

#[test]
fn wrong_shape_is_named_with_both_shapes() {
    let cfg = config();
    let f = weights_file(&cfg, true, |t| {
        let e = t.iter_mut().find(|(n, ..)| n == CONV1).unwrap();
        e.2 = vec![e.2[0], e.2[1], 9];
    });
    refused(load(&cfg, f), CONV1, "expected [8, 5, 3, 3]");
}

#[test]
fn wrong_dtype_is_named() {
    let cfg = config();
    let f = weights_file(&cfg, true, |t| {
        let e = t.iter_mut().find(|(n, ..)| n == CONV1).unwrap();
        e.1 = Dtype::I32;
    });
    refused(load(&cfg, f), CONV1, "expected F32");
}

#[test]
fn non_finite_values_are_named() {
    let cfg = config();
    for bad in [f32::NAN, f32::INFINITY] {
        let f = weights_file(&cfg, true, |t| {
            let e = t.iter_mut().find(|(n, ..)| n == CONV1).unwrap();
            e.3[8..12].copy_from_slice(&bad.to_le_bytes());
        });
        refused(load(&cfg, f), CONV1, "non-finite value");
    }
}

#[test]
fn config_comes_from_metadata_or_an_explicit_preset() {
    let cfg = config();
    assert_eq!(weights_file(&cfg, true, |_| {}).config(None).unwrap(), cfg);
    let bare = weights_file(&cfg, false, |_| {});
    let msg = bare.config(None).unwrap_err().to_string();
    assert!(msg.contains("--preset"), "{msg}");
    assert_eq!(bare.config(Some("paper")).unwrap(), ModelConfig::paper());
    // A file whose config disagrees with the explicit preset is refused rather than guessed.
    assert!(weights_file(&cfg, true, |_| {}).config(Some("paper")).is_err());
}

#[test]
fn batchnorm_is_folded_at_load() {
    // Folding changes the parameters, not the function: the folded conv + bias equal conv → BN.
    let cfg = config();
    let src = WeightSource::init(5);
    let plan = model::build(&cfg, &src).unwrap();
    let drawn: HashMap<String, Vec<f32>> = src.drawn().into_iter().map(|(n, _, d)| (n, d)).collect();
    let p = plan.params.iter().find(|p| p.name == "backbone.conv1.weight+backbone.bn1").unwrap();
    let b = plan.params.iter().find(|p| p.name == "backbone.conv1.bias+backbone.bn1").unwrap();
    let (w, g, beta, mean, var) = (
        &drawn[CONV1],
        &drawn["backbone.bn1.weight"],
        &drawn["backbone.bn1.bias"],
        &drawn["backbone.bn1.running_mean"],
        &drawn["backbone.bn1.running_var"],
    );
    let per = w.len() / g.len();
    for o in 0..g.len() {
        let s = g[o] as f64 / (var[o] as f64 + 1e-5).sqrt();
        for i in 0..per {
            assert!((p.data[o * per + i] as f64 - w[o * per + i] as f64 * s).abs() < 1e-6);
        }
        assert!((b.data[o] as f64 - (beta[o] as f64 - mean[o] as f64 * s)).abs() < 1e-6);
    }
}

#[test]
fn input_modalities_come_from_the_metadata_key_and_are_checked() {
    use topodiffuser::config::Modalities;
    use topodiffuser::weights::META_MODALITIES;
    let cfg = config();
    let mut f = weights_file(&cfg, true, |_| {});
    assert_eq!(f.config(None).unwrap().modalities, Modalities::LMH, "absent: all three");
    f.metadata.insert(META_MODALITIES.into(), "L".into());
    assert_eq!(f.config(None).unwrap().modalities, Modalities::L);
    f.metadata.insert(META_MODALITIES.into(), "LMX".into());
    let msg = f.config(None).unwrap_err().to_string();
    assert!(msg.contains("edited.safetensors") && msg.contains("`modalities`") && msg.contains("LMH, LM or L"), "{msg}");
    // The config's own field and the key must agree.
    let mut lm = cfg.clone();
    lm.modalities = Modalities::LM;
    let mut f = weights_file(&lm, true, |_| {});
    assert_eq!(f.config(None).unwrap().modalities, Modalities::LM);
    f.metadata.insert(META_MODALITIES.into(), "L".into());
    let msg = f.config(None).unwrap_err().to_string();
    assert!(msg.contains("`modalities` is L") && msg.contains("LM"), "{msg}");
}

#[test]
fn a_metadata_value_that_is_not_a_string_is_named_by_its_key() {
    // safetensors metadata maps names to strings; a config written as a JSON object (not as JSON
    // text) is refused by safetensors with a column number only.
    let header = br#"{"__metadata__":{"format":"pt","config":{"preset":"paper"}},"x":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#;
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(header);
    bytes.extend_from_slice(&[0; 4]);
    let msg = TensorFile::from_bytes(Path::new("edited.safetensors"), &bytes).err().expect("refused").to_string();
    assert!(msg.starts_with("edited.safetensors: `__metadata__` key `config`: expected a string"), "{msg}");
    assert!(msg.ends_with("got an object"), "{msg}");
    // Any other malformed header keeps safetensors' own words.
    let msg = TensorFile::from_bytes(Path::new("edited.safetensors"), &bytes[..20]).err().expect("refused").to_string();
    assert!(msg.starts_with("edited.safetensors: not a valid safetensors file: "), "{msg}");
}
