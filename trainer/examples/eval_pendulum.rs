//! Evaluates a trained Pendulum-v1 model file on the Rust port of the environment, through the
//! same forward pass the server uses: `cargo run --release -p srpo-train --example
//! eval_pendulum -- MODEL [EPISODES]`. Prints mean ± std return next to the scripted behaviours.

use anyhow::Context;
use srpo_model_format::ModelFile;
use srpo_policy::Policy;
use srpo_train::envs::pendulum::{evaluate, expert_action, medium_action};
use srpo_train::run::ACTION_SCALE_KEY;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let path = args
        .next()
        .context("usage: eval_pendulum MODEL [EPISODES]")?;
    let episodes: usize = args.next().map(|e| e.parse()).transpose()?.unwrap_or(20);
    let model = ModelFile::read(&path)?;
    let scale: f32 = model
        .info
        .extra
        .get(ACTION_SCALE_KEY)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(1.0);
    let policy = Policy::new(&model.policy);
    let (mean, std) = evaluate(episodes, 1001, |o| {
        let mut a = [0.0f32];
        policy.act(&o, &mut a).map(|_| a[0] * scale).unwrap_or(0.0)
    });
    let mut rng = srpo_nn::rng::Rng::new(7);
    let (medium, _) = evaluate(episodes, 1001, |o| medium_action(o, &mut rng));
    let (expert, _) = evaluate(episodes, 1001, |o| expert_action(o, 0.0, &mut rng));
    println!(
        "{path}: version {} return {mean:.1} ± {std:.1} over {episodes} episodes (medium behaviour {medium:.1}, noise-free expert {expert:.1})",
        model.info.model_version
    );
    Ok(())
}
