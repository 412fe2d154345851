//! Prints a trace of one heuristic episode (positions, contacts, actions every 10 steps):
//! `cargo run --release -p boxpush-sim --example trace -- pair-large 3`. A debugging aid for the
//! scripted baseline.
#![allow(clippy::unwrap_used)]
use boxpush_sim::scripted::Baseline;
use boxpush_sim::{VecEnv, VecEnvConfig, scenarios};
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let s = scenarios::make::<&str>(&args[1], &[]).unwrap();
    let seed: u64 = args[2].parse().unwrap();
    let mut env = VecEnv::new(
        s,
        VecEnvConfig {
            num_envs: 1,
            seed,
            ..Default::default()
        },
    )
    .unwrap();
    let mut p = Baseline::Heuristic.build(0);
    let n = env.spec().agents;
    let mut a = vec![0.0; n * 2];
    for t in 0..400 {
        p.act(&env, &mut a);
        let w = env.world(0);
        if t % 10 == 0 || (15..22).contains(&t) {
            print!(
                "t={t} box={:?} goal={:?} touch={:b}",
                w.box_states[0].pos, w.boxes[0].goal, w.touching[0]
            );
            for i in 0..n {
                print!(
                    " r{i}={:.2?} v={:.2?} a={:.2?}",
                    w.robot_states[i].pos,
                    w.robot_states[i].vel,
                    &a[2 * i..2 * i + 2]
                );
            }
            println!();
        }
        env.step(&a).unwrap();
        if env.terminated[0] || env.truncated[0] {
            println!("end t={t} term={}", env.terminated[0]);
            break;
        }
    }
}
