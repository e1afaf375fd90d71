use std::collections::BTreeMap;
use std::path::Path;

use serde_json::Value;
use srpo_model_format::import::{
    ImportOptions, behavior_from_state_dict, critic_from_state_dict, model_from_state_dict,
    read_state_dict,
};
use srpo_nn::nets::{IqlCritic, Mlp, ScoreNet};
use srpo_nn::rng::Rng;
use srpo_nn::tensor::{Mat, vstack};
use srpo_tests::{hopper_dir, testdata};
use srpo_train::stages::{Batch, behavior, critic, policy};

struct Fixture {
    g: Value,
    behavior: ScoreNet,
    critic: IqlCritic,
    policy: Mlp,
}

fn load() -> Fixture {
    let dir = hopper_dir();
    let text = std::fs::read_to_string(dir.join("golden_hopper_seed0.json")).expect("golden json");
    let g: Value = serde_json::from_str(&text).expect("golden parses");
    let read = |name: &str| {
        let p = dir.join(name);
        let sd = read_state_dict(&p).unwrap_or_else(|e| panic!("{e}"));
        (p, sd)
    };
    let behavior = behavior_net(&dir.join("behavior_hopper_seed0.pth"));
    assert_eq!(
        (behavior.obs_dim(), behavior.act_dim()),
        (11, 3),
        "dims inferred from the behaviour checkpoint"
    );
    let (p, sd) = read("critic_hopper_seed0.pth");
    let (cc, s, a) = critic_from_state_dict(&p, sd).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!((s, a), (11, 3), "dims inferred from the critic checkpoint");
    let critic = IqlCritic::from_component(&cc, s, a).expect("critic loads");
    let (p, sd) = read("policy_hopper_seed0.pth");
    let m =
        model_from_state_dict(&p, sd, &ImportOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    Fixture {
        g,
        behavior,
        critic,
        policy: Mlp::from_policy_weights(&m.policy),
    }
}

/// A behaviour model from an upstream state_dict (`.pth` or safetensors), dims inferred.
fn behavior_net(p: &Path) -> ScoreNet {
    let sd = read_state_dict(p).unwrap_or_else(|e| panic!("{e}"));
    let (c, s, a) = behavior_from_state_dict(p, sd).unwrap_or_else(|e| panic!("{e}"));
    ScoreNet::from_component(&c, s, a).expect("behaviour loads")
}

fn at<'a>(g: &'a Value, path: &str) -> &'a Value {
    path.split('.').fold(g, |v, k| &v[k])
}

/// A `[batch][features]` JSON array as a `[features, batch]` matrix (a 1-D array is one row).
fn mat(g: &Value, path: &str) -> Mat {
    let v = at(g, path)
        .as_array()
        .unwrap_or_else(|| panic!("{path} is an array"));
    let rows: Vec<Vec<f32>> = v
        .iter()
        .map(|r| match r.as_array() {
            Some(r) => r
                .iter()
                .map(|x| x.as_f64().expect("number") as f32)
                .collect(),
            None => vec![r.as_f64().expect("number") as f32],
        })
        .collect();
    Mat::from_fn(rows[0].len(), rows.len(), |i, j| rows[j][i])
}

fn scalar(g: &Value, path: &str) -> f32 {
    at(g, path)
        .as_f64()
        .unwrap_or_else(|| panic!("{path} is a number")) as f32
}

fn vec1(g: &Value, path: &str) -> Vec<f32> {
    mat(g, path).as_slice().to_vec()
}

/// |x − y| ≤ 1e-5 relative (plus 1e-6 absolute for values near zero), element-wise.
fn close(got: &Mat, want: &Mat, what: &str) {
    assert_eq!(got.shape(), want.shape(), "{what}: shape");
    for (x, y) in got.iter().zip(want.iter()) {
        assert!(
            (x - y).abs() <= 1e-5 * y.abs() + 1e-6,
            "{what}: {x} vs golden {y}\n got {got}\nwant {want}"
        );
    }
}

fn close_scalar(x: f32, y: f32, what: &str) {
    assert!((x - y).abs() <= 1e-5 * y.abs(), "{what}: {x} vs golden {y}");
}

#[test]
fn behaviour_model_forward_and_loss_match_pytorch() {
    let f = load();
    let g = &f.g;
    let t = vec1(g, "inputs.t");
    let s = mat(g, "inputs.s");
    let vp = srpo_nn::vp::VpSchedule::default();
    let (alpha, sigma): (Vec<f32>, Vec<f32>) = t.iter().map(|&t| vp.alpha_sigma_f32(t)).unzip();
    close(
        &Mat::from_row_slice(1, 4, &alpha),
        &mat(g, "vp.alpha"),
        "alpha",
    );
    close(
        &Mat::from_row_slice(1, 4, &sigma),
        &mat(g, "vp.sigma"),
        "sigma",
    );
    // sin/cos of phases in the hundreds: f32 rounding of the phase itself allows ~1e-5 abs
    let four = f.behavior.fourier_features(&t);
    let want = mat(g, "fourier_embed");
    assert!((&four - &want).abs().max() < 2e-5, "fourier features");
    let temb = f.behavior.time_embedding(&t);
    let want = mat(g, "time_cond_embed");
    assert!((&temb - &want).abs().max() < 2e-5, "time embedding");
    let eps = f.behavior.forward(&mat(g, "inputs.x_noisy"), &t, &s);
    close(&eps, &mat(g, "eps_pred_eval"), "eps_pred_eval");
    // eval-mode loss for the fixed (t, z): x_t = α a + σ z inside
    let l = behavior::loss(
        &f.behavior,
        &s,
        &mat(g, "inputs.a_data"),
        &t,
        &mat(g, "inputs.z"),
    );
    close_scalar(l, scalar(g, "behavior_loss_eval_mode"), "behaviour loss");
    close_scalar(l, 1.927_347_2, "behaviour loss (spec reference)");
}

#[test]
fn critic_forward_and_iql_losses_match_pytorch() {
    let mut f = load();
    let g = f.g.clone();
    let s = mat(&g, "inputs.s");
    let a = mat(&g, "inputs.a_data");
    let input = vstack(&[&a, &s]);
    let (q1, q2) = f.critic.q.both(&input);
    close(&q1, &mat(&g, "q_online_q1"), "online q1");
    close(&q2, &mat(&g, "q_online_q2"), "online q2");
    close(
        &f.critic.q.min(&input),
        &mat(&g, "q_online_min"),
        "online min",
    );
    let (t1, t2) = f.critic.q_target.both(&input);
    close(&t1, &mat(&g, "q_target_q1"), "target q1");
    close(&t2, &mat(&g, "q_target_q2"), "target q2");
    close(&f.critic.v.forward(&s), &mat(&g, "v"), "v");

    let v_next = f.critic.v.forward(&mat(&g, "iql.s_next"));
    let v = critic::v_loss(&mut f.critic, &s, &a, scalar(&g, "iql.tau"));
    close_scalar(v, scalar(&g, "iql.v_loss"), "v_loss");
    close_scalar(v, 0.011_094_583, "v_loss (spec reference)");
    let y = critic::q_targets(
        &mat(&g, "iql.r"),
        &mat(&g, "iql.d"),
        &v_next,
        scalar(&g, "iql.discount"),
    );
    close(&y, &mat(&g, "iql.q_targets"), "q targets");
    let q = critic::q_loss(&mut f.critic, &s, &a, &y);
    close_scalar(q, scalar(&g, "iql.q_loss"), "q_loss");
    close_scalar(q, 4.144_685, "q_loss (spec reference)");
}

#[test]
fn srpo_step_matches_pytorch() {
    let mut f = load();
    let g = f.g.clone();
    let s = mat(&g, "inputs.s");
    let t = vec1(&g, "inputs.t");
    let z = mat(&g, "inputs.z");
    let cfg = policy::SrpoConfig {
        beta: scalar(&g, "srpo.beta"),
        weighting: policy::Weighting::Vds,
        twin: policy::Twin::Mean,
        baseline: false,
        guidance_norm: policy::GuidanceNorm::Off,
    };
    let out = policy::srpo_grad(&mut f.policy, &f.behavior, &f.critic, &s, &t, &z, &cfg);
    close(&out.action, &mat(&g, "policy_action"), "policy action");
    close(
        &Mat::from_row_slice(1, 4, &out.w),
        &mat(&g, "srpo.wt"),
        "w_t",
    );
    close(
        &out.eps,
        &mat(&g, "srpo.eps_at_policy_action"),
        "eps at policy action",
    );
    close(
        &out.dq_da,
        &mat(&g, "srpo.dQ_da_meanTwinTarget"),
        "dQ/da of the mean target twin",
    );
    close(
        &out.action_grad,
        &mat(&g, "srpo.per_sample_action_grad"),
        "per-sample action gradient",
    );
    close_scalar(out.loss, scalar(&g, "srpo.loss"), "srpo loss");
    close_scalar(out.loss, 0.026_603_594, "srpo loss (spec reference)");
    let last = f.policy.layers.last().expect("layers");
    close(
        &last.b.grad.transpose(),
        &mat(&g, "srpo.grad_last_layer_bias"),
        "last bias gradient",
    );

    // the AntMaze variant normalises ∇ₐQ by its per-sample RMS
    let mut p2 = load();
    let rms = policy::SrpoConfig {
        guidance_norm: policy::GuidanceNorm::Sample,
        ..cfg
    };
    let out = policy::srpo_grad(&mut p2.policy, &p2.behavior, &p2.critic, &s, &t, &z, &rms);
    close(
        &out.dq_da,
        &mat(&g, "srpo.dQ_da_rms_normalized"),
        "RMS-normalised dQ/da",
    );
}

#[test]
fn pth_and_safetensors_checkpoints_import_alike() {
    // the .pth files are what the official code saves; the policy fixture exists in both
    let dir = hopper_dir();
    let a = read_state_dict(&dir.join("policy_hopper_seed0.pth")).expect("pth");
    let b = read_state_dict(&dir.join("policy_hopper_seed0.safetensors")).expect("safetensors");
    assert_eq!(a, b);
    let (bc, _, _) = behavior_from_state_dict(
        Path::new("b.pth"),
        read_state_dict(&dir.join("behavior_hopper_seed0.pth")).expect("pth"),
    )
    .expect("behaviour");
    assert_eq!(bc.tensors().len(), 33, "the 33 upstream behaviour tensors");
    let (cc, _, _) = critic_from_state_dict(
        Path::new("c.pth"),
        read_state_dict(&dir.join("critic_hopper_seed0.pth")).expect("pth"),
    )
    .expect("critic");
    assert_eq!(cc.tensors().len(), 30, "the 30 upstream critic tensors");
    // a policy file is neither a behaviour model nor a critic: a clear error naming the tensor
    let e = critic_from_state_dict(Path::new("p.pth"), a)
        .unwrap_err()
        .to_string();
    assert!(e.contains("p.pth") && e.contains("q0.q1.0.weight"), "{e}");
}

#[test]
fn behaviour_stage_trains_like_pytorch_step_by_step() {
    // PyTorch's run of upstream's update_behavior from the same initial weights and data, its
    // draws (t, z, dropout masks) made by a copy of our Rng in BehaviorStage::step's order
    // (testdata/make_behavior_run.py): what one-step parity cannot show — dropout in train
    // mode, AdamW's moments and decay over steps — has to agree here
    let dir = testdata().join("behavior-run");
    let text = std::fs::read_to_string(dir.join("run.json")).expect("run.json");
    let run: Value = serde_json::from_str(&text).expect("run.json parses");
    let int = |k: &str| run[k].as_u64().unwrap_or_else(|| panic!("run.json: {k}"));
    let (steps, n) = (int("steps") as usize, int("batch") as usize);
    let losses = vec1(&run, "losses");
    let (s, a) = (mat(&run, "s"), mat(&run, "a"));
    let init = behavior_net(&dir.join("init.safetensors"));
    let want = behavior_net(&dir.join("final.safetensors"));
    let mut st = behavior::BehaviorStage::resume(init.clone(), scalar(&run, "lr"));
    let mut rng = Rng::new(int("seed"));
    let zeros = |rows| Mat::zeros(rows, n);
    for (k, want_loss) in losses.iter().enumerate().take(steps) {
        let col = (k % (s.ncols() / n)) * n;
        let batch = Batch {
            s: s.columns(col, n).into_owned(),
            a: a.columns(col, n).into_owned(),
            r: zeros(1),
            s_next: zeros(s.nrows()),
            d: zeros(1),
        };
        let l = st.step(&batch, &mut rng);
        assert!(
            (l - want_loss).abs() <= 1e-5 * want_loss.abs(),
            "step {k}: loss {l} vs PyTorch {want_loss}"
        );
    }
    // each tensor's change over the run, not its value: a wrong update would hide in the
    // initial weights' size
    let (t0, t1, got) = (init.to_tensors(), want.to_tensors(), st.net.to_tensors());
    for (name, w0) in &t0 {
        let delta = |t: &BTreeMap<String, _>| -> Vec<f32> {
            let t: &srpo_model_format::Tensor = &t[name];
            t.data.iter().zip(&w0.data).map(|(x, y)| x - y).collect()
        };
        let (d_want, d_got) = (delta(&t1), delta(&got));
        let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
        let err: Vec<f32> = d_got.iter().zip(&d_want).map(|(x, y)| x - y).collect();
        assert!(
            norm(&err) <= 1e-4 * norm(&d_want) + 1e-7,
            "{name}: change over {steps} steps off by {} of {}",
            norm(&err),
            norm(&d_want)
        );
    }
}
