//! `srpo-kernels`: the machine's FMA limit and how close the training kernels come to it.
//!
//! Measures, in one run: the FMA peak (a register-only loop of independent FMAs, best of five)
//! on 1 and N threads for every kernel this CPU runs; the training GEMM at the stages' shapes (the
//! behaviour model's 256↔1024 layers at batch 256 and 2048: forward, weight gradient, input
//! gradient); and one step of each training stage, with the GEMM FLOP/s the step sustains
//! (multiply-adds counted by `srpo-compute`), each as a share of the peak at that thread
//! count. Medians of `--reps` timed repetitions. Each GEMM repetition also measures the peak
//! just before it, and the GEMM's share is given against that too (the median of the
//! repetitions' shares): on a shared machine the rate moves within a minute, and the
//! register-only loop does not feel a neighbour's cache traffic that the GEMM does. On two
//! threads or more each shape is also timed as the behaviour step runs it there: two half-batch
//! products side by side, each on its own thread, reading one weight matrix where the layer's
//! weights are an operand (`split` "halves", against "product": one product split over the
//! pool).
#![forbid(unsafe_code)]

use std::time::Instant;

use anyhow::{Context, Result};
use clap::Parser;
use serde_json::json;
use srpo_compute::Kernel;
use srpo_compute::gemm::{self, Operand};
use srpo_compute::peak::fma_gflops;
use srpo_model_format::{BehaviorSpec, CriticSpec};
use srpo_nn::nets::{IqlCritic, ScoreNet};
use srpo_nn::rng::Rng;
use srpo_train::stages::Batch;
use srpo_train::stages::behavior::BehaviorStage;
use srpo_train::stages::critic::{CriticStage, IqlConfig};
use srpo_train::stages::policy::PolicyStage;

/// FMA peak, training GEMMs and training steps, each as a share of the peak.
#[derive(Debug, Parser)]
#[command(name = "srpo-kernels", version)]
struct Cli {
    /// Thread counts to measure (the rayon pool's size for GEMMs and steps).
    #[arg(long, value_delimiter = ',', default_values_t = [1, 2])]
    threads: Vec<usize>,
    /// Batch sizes of the GEMM shapes and the steps.
    #[arg(long, value_delimiter = ',', default_values_t = [256, 2048])]
    batches: Vec<usize>,
    /// Timed repetitions per figure (the median is reported).
    #[arg(long, default_value_t = 7)]
    reps: usize,
    /// What to measure (the shares need `peak`).
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Section::Peak, Section::Gemm, Section::Steps])]
    sections: Vec<Section>,
    /// The training stages the `steps` section times (one alone, for a profile of it).
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Stage::Behaviour, Stage::Critic, Stage::Policy])]
    stages: Vec<Stage>,
    /// One JSON object per figure on stdout instead of the text report (what
    /// `scripts/torch-side-by-side.sh` reads).
    #[arg(long)]
    json: bool,
}

/// A part of the report.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Section {
    /// The FMA peak.
    Peak,
    /// The training GEMM at the stages' shapes.
    Gemm,
    /// One step of each training stage.
    Steps,
}

/// A training stage of `srpo-train`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Stage {
    /// The diffusion behaviour model (ε-matching).
    Behaviour,
    /// IQL's twin Q and V.
    Critic,
    /// SRPO's policy extraction.
    Policy,
}

/// The trainer's allocator, so that steps pay what they pay in `srpo-train` (jemalloc keeps
/// freed pages; glibc returns the large activations' pages and faults them in again).
#[global_allocator]
static ALLOC: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

/// Iterations of the FMA loop measured beside each GEMM repetition: about 20 ms per thread
/// at this machine's rate, long enough that starting its threads costs under 1 %.
const PROBE_ITERS: u64 = 10_000_000;

/// HalfCheetah's widths, the paper's networks.
const DIMS: (usize, usize) = (17, 6);

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median seconds of `reps` runs of `f` after one warm-up run.
fn time(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    median(
        (0..reps.max(1))
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

/// A GEMM shape of the behaviour model's 256 ↔ 1024 layers.
#[derive(Debug, Clone)]
struct GemmShape {
    /// What the product is in the step.
    name: &'static str,
    m: usize,
    k: usize,
    n: usize,
    /// Whether op(a) and op(b) are the stored matrices' transposes.
    transposed: (bool, bool),
    /// Whether op(a) is the layer's weight matrix, which the step's two halves read from one
    /// place (the weight gradient's operands are both the half's own).
    weights_first: bool,
}

/// The behaviour step's products at batch `b`: forward, weight gradient, input gradient.
fn gemm_shapes(b: usize) -> [GemmShape; 4] {
    let shape = |name, (m, k, n), transposed, weights_first| GemmShape {
        name,
        m,
        k,
        n,
        transposed,
        weights_first,
    };
    [
        shape("fwd 256->1024", (1024, 256, b), (false, false), true),
        shape("fwd 1024->256", (256, 1024, b), (false, false), true),
        shape("dW 1024x256", (1024, b, 256), (false, true), false),
        shape("dx 1024->256", (256, 1024, b), (true, false), true),
    ]
}

/// One product's operands and result, in buffers of its own.
struct GemmCase {
    shape: GemmShape,
    a: Vec<f32>,
    b: Vec<f32>,
    c: Vec<f32>,
}

impl GemmCase {
    /// A case of `shape` with buffers of its own.
    fn new(shape: GemmShape) -> Self {
        let fill =
            |len: usize| -> Vec<f32> { (0..len).map(|i| ((i % 97) as f32 * 0.01).sin()).collect() };
        let GemmShape { m, k, n, .. } = shape;
        GemmCase {
            shape,
            a: fill(m * k),
            b: fill(k * n),
            c: vec![0.0; m * n],
        }
    }

    /// `c = a · b` on `kernel`'s path.
    fn run(&mut self, kernel: Kernel) {
        product(kernel, &self.shape, &self.a, &self.b, &mut self.c);
    }

    /// This half and `other` side by side, each on its own thread, both reading this case's
    /// op(a) where it is the layer's weights, as the step's halves do.
    fn run_beside(&mut self, other: &mut GemmCase, kernel: Kernel) {
        let GemmCase { shape, a, b, c } = self;
        let GemmCase {
            shape: other_shape,
            a: other_a,
            b: other_b,
            c: other_c,
        } = other;
        let (a, other_a): (&[f32], &[f32]) = (a, other_a);
        let other_a = if shape.weights_first { a } else { other_a };
        rayon::join(
            || gemm::on_this_thread(|| product(kernel, shape, a, b, c)),
            || gemm::on_this_thread(|| product(kernel, other_shape, other_a, other_b, other_c)),
        );
    }
}

/// `c = a · b` for `shape` on `kernel`'s path.
fn product(kernel: Kernel, shape: &GemmShape, a: &[f32], b: &[f32], c: &mut [f32]) {
    let GemmShape {
        m,
        k,
        n,
        transposed,
        ..
    } = *shape;
    let a = Operand::seen_as(a, (m, k), transposed.0);
    let b = Operand::seen_as(b, (k, n), transposed.1);
    gemm::gemm_with(kernel, 1.0, a, b, 0.0, c, m);
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    let best = Kernel::best();
    let mut peak = Vec::new();
    let heading = |text: &str| {
        if !cli.json {
            println!("{text}");
        }
    };
    if cli.sections.contains(&Section::Peak) {
        heading("# FMA peak (register-only loop), GFLOP/s");
    }
    for &t in cli
        .threads
        .iter()
        .filter(|_| cli.sections.contains(&Section::Peak))
    {
        for k in Kernel::available() {
            // the limit is the best rate seen: anything else on the machine only lowers it
            let g = (0..5)
                .map(|_| fma_gflops(k, t, 50_000_000))
                .fold(0.0, f64::max);
            if cli.json {
                let row = json!({"section": "peak", "kernel": k.name(), "threads": t, "gflops": g});
                println!("{row}");
            } else {
                println!("{:10} threads={t}  {g:7.1}", k.name());
            }
            if k == best {
                peak.push((t, g));
            }
        }
    }
    let peak_at = |t: usize| peak.iter().find(|p| p.0 == t).map_or(f64::NAN, |p| p.1);

    // the training GEMM's paths here: ours where the CPU has AVX-512, beside matrixmultiply's
    // (which picks its own SIMD level), so one run compares them
    let mut paths = vec![(best, gemm::path_name(best))];
    if best == Kernel::Avx512 {
        let other = Kernel::available().into_iter().find(|&k| k != best);
        paths.extend(other.map(|k| (k, gemm::path_name(k))));
    }
    if cli.sections.contains(&Section::Gemm) {
        heading(
            "\n# training GEMM, GFLOP/s and share of the peak at that thread count (paths alternated):\n\
             # of the best peak above, and the median of each repetition's share of a peak\n\
             # measured just before it",
        );
    }
    for &t in cli
        .threads
        .iter()
        .filter(|_| cli.sections.contains(&Section::Gemm))
    {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build()
            .context("building the thread pool")?;
        // one product split over the pool, and (on two threads or more) the behaviour step's
        // way: the batch's two halves side by side, each half's product on its own thread
        let mut variants: Vec<_> = paths.iter().map(|&(k, p)| (k, p, false)).collect();
        if t >= 2 {
            variants.extend(paths.iter().map(|&(k, p)| (k, p, true)));
        }
        for &b in &cli.batches {
            for (shape, half) in gemm_shapes(b).into_iter().zip(gemm_shapes(b / 2)) {
                let mut product = GemmCase::new(shape.clone());
                let (mut first, mut second) = (GemmCase::new(half.clone()), GemmCase::new(half));
                // the halves' flops are their own (an odd batch's halves leave a column out)
                let flops = |s: &GemmShape| 2.0 * (s.m * s.k * s.n) as f64;
                let (whole_flops, halves_flops) = (flops(&shape), 2.0 * flops(&first.shape));
                // the variants alternate, one product each per repetition, so the machine's
                // drift between minutes falls on all; and each repetition measures the peak
                // right before its products, so a share can be taken against the rate the
                // machine gave at that moment (it moves by tens of percent within a minute)
                let mut rates = vec![Vec::new(); variants.len()];
                let mut beside = Vec::new();
                pool.install(|| {
                    for rep in 0..=cli.reps.max(1) {
                        let probe = fma_gflops(best, t, PROBE_ITERS);
                        // the pool's threads slept through the probe: wake them untimed
                        product.run(paths[0].0);
                        for (&(kernel, _, halved), rs) in variants.iter().zip(&mut rates) {
                            let t0 = Instant::now();
                            if halved {
                                first.run_beside(&mut second, kernel);
                            } else {
                                product.run(kernel);
                            }
                            // the first round warms the packing buffers and caches
                            if rep > 0 {
                                let f = if halved { halves_flops } else { whole_flops };
                                rs.push(f / t0.elapsed().as_secs_f64() / 1e9);
                            }
                        }
                        if rep > 0 {
                            beside.push(probe);
                        }
                    }
                });
                let GemmShape { name, m, k, n, .. } = shape;
                for (&(_, path, halved), rs) in variants.iter().zip(rates) {
                    let paired =
                        100.0 * median(rs.iter().zip(&beside).map(|(g, p)| g / p).collect());
                    let g = median(rs);
                    let share = 100.0 * g / peak_at(t);
                    let split = if halved { "halves" } else { "product" };
                    if cli.json {
                        let row = json!({"section": "gemm", "threads": t, "batch": b,
                            "shape": name, "path": path, "split": split, "m": m, "k": k,
                            "n": n, "gflops": g, "peak_percent": share,
                            "beside_peak_percent": paired});
                        println!("{row}");
                    } else {
                        println!(
                            "threads={t} batch={b:5} {name:14} {m:5}x{k:5}x{n:5} {path:14} {split:7} {g:7.1} GFLOP/s  {share:5.1} %  {paired:5.1} %"
                        );
                    }
                }
            }
        }
    }
    if !cli.sections.contains(&Section::Steps) {
        return Ok(());
    }

    heading("\n# training steps: steps/s, GEMM GFLOP/s over the whole step, share of the peak");
    let (s, a) = DIMS;
    for &t in &cli.threads {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build()
            .context("building the thread pool")?;
        for &b in &cli.batches {
            pool.install(|| {
                let mut rng = Rng::new(1);
                let data = Batch::random(DIMS, b, &mut rng);
                let behavior = ScoreNet::init(BehaviorSpec::default(), s, a, &mut rng);
                let critic = IqlCritic::init(CriticSpec::default(), s, a, &mut rng);
                let mut step_rng = rng.fork();
                let report = |stage: &str, f: &mut dyn FnMut()| {
                    let macs0 = gemm::macs_done();
                    let reps = cli.reps;
                    let secs = time(reps, &mut *f);
                    let macs = (gemm::macs_done() - macs0) as f64 / (reps + 1) as f64;
                    let g = 2.0 * macs / secs / 1e9;
                    let share = 100.0 * g / peak_at(t);
                    if cli.json {
                        let row = json!({"section": "steps", "threads": t, "batch": b,
                            "stage": stage, "steps_per_s": 1.0 / secs, "gflops": g,
                            "peak_percent": share});
                        println!("{row}");
                    } else {
                        println!(
                            "threads={t} batch={b:5} {stage:9} {:8.2} steps/s  {g:7.1} GFLOP/s  {share:5.1} %",
                            1.0 / secs
                        );
                    }
                };
                // every stage is built (the random streams stay the same whichever are timed)
                let mut behaviour_stage =
                    BehaviorStage::new(BehaviorSpec::default(), s, a, 3e-4, &mut rng);
                let mut critic_stage = CriticStage::resume(critic.clone(), IqlConfig::default());
                let mut policy_stage = PolicyStage::upstream(s, a, 0.05, &mut rng);
                let mut policy_rng = rng.fork();
                for stage in &cli.stages {
                    match stage {
                        Stage::Behaviour => report("behaviour", &mut || {
                            behaviour_stage.step(&data, &mut step_rng);
                        }),
                        Stage::Critic => report("critic", &mut || {
                            critic_stage.step(&data);
                        }),
                        Stage::Policy => report("policy", &mut || {
                            policy_stage.step(&data.s, &data.a, &behavior, &critic, &mut policy_rng);
                        }),
                    }
                }
            });
        }
    }
    Ok(())
}
