//! Flies one seeded trial as `evaluate` does and prints every control step as CSV: the truth
//! (heights, the UAV's position relative to the marker, velocities, the UGV), what the LVS saw
//! and the action. The way to see why a trial failed.
//!
//! ```sh
//! cargo run --release -p train --example trace -- --scenario b --seed 1001 --policy models/land-acl-td3.onnx
//! cargo run --release -p train --example trace -- --scenario b --seed 1001 --controller-pid
//! cargo run --release -p train --example trace -- --scenario scenarios/fast.toml --seed 5000 --controller-pid --action-scale 5,5,1
//! ```

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use policy::Policy;
use sitl::world::Scenario;
use train::env::{EnvParams, LandingEnv};
use train::evaluate::{pid_setup, PidPilot, Pilot, PolicyPilot};

#[derive(Debug, Parser)]
#[command(about = "Print one evaluation trial step by step as CSV")]
struct Args {
    /// A built-in scenario (a, b, basic, default, frontier) or a scenario file.
    #[arg(long, default_value = "a")]
    scenario: String,
    /// The trial's seed (evaluate's trial i of --seed S is seed S + i).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The policy to fly.
    #[arg(long, required_unless_present = "controller_pid")]
    policy: Option<PathBuf>,
    /// Fly the PID baseline instead.
    #[arg(long)]
    controller_pid: bool,
    /// The PID baseline's full command, N,E,D in m/s (a policy's is in its contract).
    #[arg(long, value_delimiter = ',', num_args = 1, requires = "controller_pid")]
    action_scale: Option<Vec<f32>>,
    /// The PID baseline's gains and limits from a TOML file, as `evaluate --pid-params`.
    #[arg(long, requires = "controller_pid")]
    pid_params: Option<PathBuf>,
}

fn run(args: Args) -> Result<(), String> {
    let scenario = Scenario::named_or_file(&args.scenario).map_err(|e| e.to_string())?;
    let (params, mut pilot): (EnvParams, Box<dyn Pilot>) = match &args.policy {
        Some(path) if !args.controller_pid => {
            let policy = Policy::load(path).map_err(|e| e.to_string())?;
            let params = EnvParams::from_contract(policy.contract()).map_err(|e| e.to_string())?;
            (params, Box::new(PolicyPilot(policy)))
        }
        _ => {
            let (params, gains) =
                pid_setup(args.action_scale.as_deref(), args.pid_params.as_deref())?;
            let pid = PidPilot::new(gains, &params);
            (params, Box::new(pid))
        }
    };
    let mut env = LandingEnv::new(params).map_err(|e| e.to_string())?;
    let mut obs = env.reset(&scenario.sample(args.seed), args.seed);
    let start_s = env.world().t_s();
    println!(
        "t_s,height_m,range_m,offset_north_m,offset_east_m,uav_vn_m_s,uav_ve_m_s,ugv_speed_m_s,\
         ugv_heading_rad,detected,frames_since_detection,action_n,action_e,action_d"
    );
    let end = loop {
        if let Some(end) = env.world().episode_end() {
            break end;
        }
        let action = pilot.act(&env, &obs)?;
        let world = env.world();
        let uav = world.uav();
        let offset = uav.position_ned_m - world.marker_position_ned_m();
        let lvs = env.lvs_output();
        println!(
            "{:.2},{:.3},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{},{},{:.3},{:.3},{:.3}",
            world.t_s() - start_s,
            -uav.position_ned_m.z,
            world
                .rangefinder_m()
                .map_or("".into(), |r| format!("{r:.3}")),
            offset.x,
            offset.y,
            uav.velocity_ned_m_s.x,
            uav.velocity_ned_m_s.y,
            world.ugv().speed_m_s,
            world.ugv().heading_rad,
            u8::from(lvs.detection.is_some()),
            lvs.frames_since_detection,
            action[0],
            action[1],
            action[2],
        );
        obs = env.step(action).obs;
    };
    eprintln!(
        "{:?} ({:?}), landing distance {:.3} m",
        end.outcome, end.reason, end.landing_distance_m
    );
    Ok(())
}

fn main() -> ExitCode {
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("trace: error: {e}");
            ExitCode::FAILURE
        }
    }
}
