use train::env::{EnvParams, LandingEnv};
use train::evaluate::{Pilot, PidPilot, PolicyPilot};
use train::baseline::PidParams;
use sitl::world::Scenario;
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let scen = Scenario::by_name(&a[1]).unwrap();
    let seed: u64 = a[2].parse().unwrap();
    let mut pilot: Box<dyn Pilot>;
    let params;
    if a[3] == "pid" {
        params = EnvParams::default();
        pilot = Box::new(PidPilot::new(PidParams::default(), &params));
    } else {
        let policy = companion::policy::Policy::load(std::path::Path::new(&a[3])).unwrap();
        params = EnvParams::from_contract(policy.contract()).unwrap();
        pilot = Box::new(PolicyPilot(policy));
    }
    let mut env = LandingEnv::new(params).unwrap();
    let mut obs = env.reset(&scen.sample(seed), seed);
    let t0 = env.world().t_s();
    loop {
        if let Some(e) = env.world().episode_end() { println!("END {:?}", e); break; }
        let act = pilot.act(&env, &obs).unwrap();
        let w = env.world();
        let d = w.uav().position_ned_m - w.marker_position_ned_m();
        let l = env.lvs_output();
        println!("t {:5.1} alt {:4.2} rel {:+5.2} {:+5.2} uavv {:+4.2} {:+4.2} ugv {:.2} hdg {:+5.2} det {} fsd {} trk {} act {:+4.2} {:+4.2} {:+4.2} st {:?}",
            w.t_s()-t0, -w.uav().position_ned_m.z, d.x, d.y, w.uav().velocity_ned_m_s.x, w.uav().velocity_ned_m_s.y,
            w.ugv().speed_m_s, w.ugv().heading_rad, l.detection.is_some() as u8, l.frames_since_detection, l.tracked as u8, act[0], act[1], act[2],
            l.state.iter().map(|v| (v*100.0).round()/100.0).collect::<Vec<_>>());
        obs = env.step(act).obs;
    }
}
