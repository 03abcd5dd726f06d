//! Measures a scripted demonstrator's stacking success over seeded episodes.
//!
//! `expert_eval [primary|secondary|non-expert] [episodes] [first_seed]`
//! prints one line per failed episode and a JSON summary.
use sim::expert::{Demonstrator, ScriptedExpert};
use sim::stack::EVAL_EPISODE_STEPS;
use sim::{Env, StackEnv};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let kind = match args.get(1).map(String::as_str).unwrap_or("primary") {
        "secondary" => Demonstrator::Secondary,
        "non-expert" => Demonstrator::NonExpert,
        _ => Demonstrator::Primary,
    };
    let episodes: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(50);
    let first: u64 = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(0);
    let mut env = StackEnv::new(64).expect("scene loads");
    let mut successes = 0;
    let mut first_success_steps = Vec::new();
    let start = std::time::Instant::now();
    for seed in first..first + episodes {
        env.reset(seed);
        let mut expert = ScriptedExpert::new(kind, seed);
        let mut first_success = None;
        let mut last = Default::default();
        let mut max_dense = 0.0f32;
        for t in 0..EVAL_EPISODE_STEPS {
            let before = expert.phase_name();
            let a = expert.act(&env);
            if std::env::var_os("TRACE_PHASES").is_some() && before != expert.phase_name() {
                let f = env.facts();
                let q = env.block_pose(sim::stack::Block::Orange).quat;
                let tilt = (1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2]))
                    .acos()
                    .to_degrees();
                println!(
                    "  t={t} {before} -> {} orange {:.3?} tilt {tilt:.1} grip {:.3?} touch {} fingers {:.2?}",
                    expert.phase_name(),
                    f.orange,
                    f.grip,
                    f.hand_touches_orange,
                    &env.arm_qpos()[6..]
                );
            }
            last = env.step(&a);
            if std::env::var_os("TRACE_STEPS").is_some() {
                let f = env.facts();
                let d = env.data();
                let m = d.model();
                let names: Vec<String> = (0..d.ncon())
                    .map(|i| d.contact(i))
                    .filter(|c| {
                        m.name(sim::ObjKind::Geom, c.geom1).as_deref() == Some("orange_geom")
                            || m.name(sim::ObjKind::Geom, c.geom2).as_deref() == Some("orange_geom")
                    })
                    .map(|c| {
                        format!(
                            "{}-{}",
                            m.name(sim::ObjKind::Geom, c.geom1).unwrap_or_default(),
                            m.name(sim::ObjKind::Geom, c.geom2).unwrap_or_default()
                        )
                    })
                    .collect();
                println!("    {names:?}");
                println!(
                    "    t={t} {} orange {:.3?} grip {:.3?} touch {} q {:.2?} a {:.2?}",
                    expert.phase_name(),
                    f.orange,
                    f.grip,
                    f.hand_touches_orange,
                    env.arm_qpos(),
                    a
                );
            }
            max_dense = max_dense.max(last.dense_reward);
            if last.success && first_success.is_none() {
                first_success = Some(t);
            }
        }
        if last.success {
            successes += 1;
            first_success_steps.push(first_success.unwrap_or(0));
        } else {
            let f = env.facts();
            println!(
                "seed {seed}: fail; max dense {max_dense}, final {:?}, orange {:?} pink {:?} grip {:?}",
                last, f.orange, f.pink, f.grip
            );
        }
    }
    let mean_steps = first_success_steps.iter().map(|&s| s as f64).sum::<f64>()
        / first_success_steps.len().max(1) as f64;
    println!(
        "{{\"demonstrator\":\"{kind:?}\",\"episodes\":{episodes},\"successes\":{successes},\"success_rate\":{:.3},\"mean_steps_to_success\":{mean_steps:.1},\"seconds\":{:.1}}}",
        successes as f64 / episodes as f64,
        start.elapsed().as_secs_f64()
    );
}
