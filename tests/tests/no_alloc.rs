use srpo_policy::{Kernel, Policy, Scratch, SplitPolicy};
use srpo_tests::{Rng, random_policy};

#[test]
fn act_does_not_allocate_after_warm_up() {
    let mut rng = Rng(3);
    let w = random_policy(&[17, 256, 256, 6], &mut rng, true);
    let obs = rng.vec(17, 1.0);
    for kernel in Kernel::available() {
        let p = Policy::with_kernel(&w, kernel).unwrap_or_else(|e| panic!("{e}"));
        let mut action = [0.0f32; 6];
        p.act(&obs, &mut action).unwrap_or_else(|e| panic!("{e}")); // warms the thread scratch
        let info = allocation_counter::measure(|| {
            for _ in 0..100 {
                p.act(&obs, &mut action).unwrap_or_else(|e| panic!("{e}"));
            }
        });
        assert_eq!(info.count_total, 0, "{kernel}: act allocated");
        let mut s = Scratch::for_batch(&p, 8);
        let batch = rng.vec(17 * 8, 1.0);
        let mut out = [0.0f32; 6 * 8];
        let info = allocation_counter::measure(|| {
            p.act_batch_with(&mut s, &batch, &mut out)
                .unwrap_or_else(|e| panic!("{e}"));
        });
        assert_eq!(info.count_total, 0, "{kernel}: act_batch_with allocated");
        p.act_batch(&batch, &mut out)
            .unwrap_or_else(|e| panic!("{e}")); // warms the thread scratch
        let info = allocation_counter::measure(|| {
            for _ in 0..10 {
                p.act_batch(&batch, &mut out)
                    .unwrap_or_else(|e| panic!("{e}"));
            }
        });
        assert_eq!(info.count_total, 0, "{kernel}: act_batch allocated");
        let split = SplitPolicy::new(p, 2, "no-alloc").unwrap_or_else(|e| panic!("{e}"));
        let batch = rng.vec(17 * 64, 1.0);
        let mut out = [0.0f32; 6 * 64];
        for _ in 0..3 {
            // grows the shares' buffers (split or not: that depends on the gaps)
            split
                .act_batch(&batch, &mut out)
                .unwrap_or_else(|e| panic!("{e}"));
        }
        let info = allocation_counter::measure(|| {
            for _ in 0..10 {
                split
                    .act_batch(&batch, &mut out)
                    .unwrap_or_else(|e| panic!("{e}"));
            }
        });
        assert_eq!(
            info.count_total, 0,
            "{kernel}: SplitPolicy::act_batch allocated"
        );
    }
}

#[test]
fn a_diffusion_sampler_allocates_nothing_per_action() {
    use srpo_diffusion::{LearnedSampler, SamplerConfig, SamplerKind};
    let model = srpo_tests::tiny_full_model(1, 4);
    let obs = [0.1f32, -0.2, 0.3, 0.0, 0.5];
    let mut action = [0.0f32; 2];
    for kind in SamplerKind::ALL {
        // one thread: every step of the action runs on the measured thread
        let s = LearnedSampler::from_model(&model, SamplerConfig::new(kind))
            .unwrap_or_else(|e| panic!("{e}"));
        s.act(&obs, &mut action).unwrap_or_else(|e| panic!("{e}"));
        let info = allocation_counter::measure(|| {
            for _ in 0..20 {
                s.act(&obs, &mut action).unwrap_or_else(|e| panic!("{e}"));
            }
        });
        assert_eq!(info.count_total, 0, "{}: act allocated", kind.name());
    }
}
