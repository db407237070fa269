//! Smoke runs of every learner on the real environment (camera + LVS + world) with a tiny
//! budget, and the same seed giving the same trial bit for bit.

use train::land_acl::TaskSet;
use train::learner::Algo;
use train::run::{Curriculum, Demos, EpisodeRecord, Phase, TrainConfig, Trial};

/// Short episodes and few updates, so a debug build runs them in seconds.
fn tiny(algo: Algo, curriculum: Curriculum) -> TrainConfig {
    tiny_of("paper", algo, curriculum)
}

/// Preset `preset` with short episodes and few updates.
fn tiny_of(preset: &str, algo: Algo, curriculum: Curriculum) -> TrainConfig {
    let mut config = TrainConfig::preset(preset, algo, curriculum).unwrap();
    config.episodes = 2;
    config.env.max_episode_s = 2.0;
    config.td3.hidden = vec![16, 16];
    config.sac.hidden = vec![16, 16];
    config.schedule.iterations_per_episode = 2;
    config.schedule.updates_per_iteration = 2;
    config.land_acl.test_every = 1;
    config.land_acl.test_episodes = 1;
    config.land_acl.test_successes = 1;
    config
}

fn run(config: &TrainConfig) -> Vec<EpisodeRecord> {
    let mut trial = Trial::new(config, 0).unwrap();
    let mut records = Vec::new();
    while !trial.finished() {
        records.extend(trial.next_episode().unwrap());
    }
    records
}

fn check(records: &[EpisodeRecord], curriculum: Curriculum) {
    let train: Vec<_> = records.iter().filter(|r| r.phase == Phase::Train).collect();
    assert_eq!(train.len(), 2);
    for r in &train {
        assert!(r.steps > 0 && r.episode_return.is_finite(), "{r:?}");
        assert!(r.critic_loss.is_finite(), "the learner trained: {r:?}");
    }
    match curriculum {
        Curriculum::LandAcl => {
            assert!(train
                .iter()
                .all(|r| r.dd_loss.is_finite() && r.probability.is_finite()));
            // A capability test after each training episode, at the critical difficulty.
            assert_eq!(records.iter().filter(|r| r.phase == Phase::Test).count(), 2);
            let test = records.iter().find(|r| r.phase == Phase::Test).unwrap();
            assert_eq!(test.task, TaskSet::paper().critical(test.task_type));
        }
        Curriculum::None => assert!(train.iter().all(|r| r.dd_loss.is_nan())),
    }
}

#[test]
fn td3_with_land_acl_runs_and_repeats_bit_for_bit() {
    let config = tiny(Algo::Td3, Curriculum::LandAcl);
    let a = run(&config);
    check(&a, Curriculum::LandAcl);
    let b = run(&config);
    assert_eq!(format!("{a:?}"), format!("{b:?}"));
    let mut other = config.clone();
    other.seed = 1;
    assert_ne!(format!("{a:?}"), format!("{:?}", run(&other)));
}

#[test]
fn sac_with_land_acl_runs() {
    check(
        &run(&tiny(Algo::Sac, Curriculum::LandAcl)),
        Curriculum::LandAcl,
    );
}

#[test]
fn td3_and_sac_without_curriculum_run() {
    check(&run(&tiny(Algo::Td3, Curriculum::None)), Curriculum::None);
    let sac = tiny(Algo::Sac, Curriculum::None);
    let a = run(&sac);
    check(&a, Curriculum::None);
    assert_eq!(format!("{a:?}"), format!("{:?}", run(&sac)));
}

#[test]
fn presets_and_config_checks() {
    assert!(TrainConfig::preset("nope", Algo::Td3, Curriculum::None).is_err());
    let fast = TrainConfig::preset("fast", Algo::Td3, Curriculum::LandAcl).unwrap();
    assert_ne!(
        fast.schedule,
        TrainConfig::preset("paper", Algo::Td3, Curriculum::LandAcl)
            .unwrap()
            .schedule
    );
    let mut bad = fast.clone();
    bad.land_acl.eta = 0.95;
    assert!(bad.validate().is_err());
    for scale in [0.0, -1.0, f32::NAN] {
        let mut bad = fast.clone();
        bad.schedule.reward_scale = scale;
        assert!(bad.validate().is_err(), "reward_scale {scale}");
    }
    for rho in [1.0, -0.1, f64::NAN] {
        let mut bad = fast.clone();
        bad.td3.exploration_correlation = rho;
        assert!(bad.validate().is_err(), "exploration_correlation {rho}");
    }
    for penalty in [-1.0, f64::INFINITY, f64::NAN] {
        let mut bad = fast.clone();
        bad.td3.pre_tanh_penalty = penalty;
        assert!(bad.validate().is_err(), "pre_tanh_penalty {penalty}");
    }
    let mut bad = fast.clone();
    bad.schedule.n_step = 0;
    assert!(bad.validate().is_err(), "n_step 0");
    let text = toml::to_string(&fast).unwrap();
    let back: TrainConfig = toml::from_str(&text).unwrap();
    assert_eq!(back, fast);
}

#[test]
fn a_trained_policy_exports_and_flies_the_same_through_the_policy_runtime() {
    let config = tiny(Algo::Td3, Curriculum::None);
    let mut trial = Trial::new(&config, 0).unwrap();
    trial.next_episode().unwrap();
    let dir = std::env::temp_dir().join(format!("train-smoke-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("policy.onnx");
    let provenance = [("algo".to_string(), "td3".to_string())]
        .into_iter()
        .collect();
    let contract = config.env.contract(provenance);
    policy::onnx::export(&trial.learner().policy_mlp().unwrap(), &contract, &path).unwrap();
    let policy = policy::Policy::load(&path).unwrap();
    assert_eq!(policy.contract(), &contract);
    let mlp = trial.learner().policy_mlp().unwrap();
    for k in 0..5 {
        let obs: Vec<f32> = (0..9)
            .map(|i| ((i * 7 + k * 3) % 10) as f32 / 10.0)
            .collect();
        let runtime = policy.act(&obs).unwrap();
        let candle = mlp.forward(&obs);
        for (a, b) in runtime.iter().zip(&candle) {
            assert!((a - b).abs() < 1e-5, "{runtime:?} vs {candle:?}");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn td3_with_demonstrations_runs_and_repeats_bit_for_bit() {
    // 2 s episodes: the PID does not land in them, so no flight of its becomes a demonstration,
    // but relabelling makes every training step one, so TD3+BC's updates run; the cloning
    // itself is tested in `td3`.
    let mut config = tiny(Algo::Td3, Curriculum::LandAcl);
    config.demos = Demos {
        demo_episodes: 2,
        bc_updates: 4,
        bc_alpha: 2.5,
        relabel: true,
    };
    let a = run(&config);
    check(&a, Curriculum::LandAcl);
    let demos: Vec<_> = a.iter().filter(|r| r.phase == Phase::Demo).collect();
    assert_eq!(demos.len(), 2);
    assert!(
        demos.iter().all(|r| r.steps > 0 && r.episode == 0),
        "{demos:?}"
    );
    assert_ne!(
        demos[0].task, demos[1].task,
        "each demonstration draws its task"
    );
    let train: Vec<_> = a.iter().filter(|r| r.phase == Phase::Train).collect();
    assert!(train.iter().all(|r| r.actor_loss.is_finite()), "{train:?}");
    assert_eq!(format!("{a:?}"), format!("{:?}", run(&config)));
}

#[test]
fn demonstrations_are_checked() {
    for algo in [Algo::Td3, Algo::Sac] {
        TrainConfig::preset("fast", algo, Curriculum::LandAcl)
            .unwrap()
            .validate()
            .unwrap();
    }
    let mut sac = TrainConfig::preset("paper", Algo::Sac, Curriculum::None).unwrap();
    sac.demos.demo_episodes = 3;
    sac.demos.bc_updates = 10;
    assert!(sac.validate().is_err(), "behaviour cloning is TD3's");
    let mut td3 = TrainConfig::preset("paper", Algo::Td3, Curriculum::None).unwrap();
    td3.demos.bc_alpha = 2.5;
    assert!(td3.validate().is_err(), "TD3+BC needs demonstrations");
    td3.demos.demo_episodes = 3;
    td3.validate().unwrap();
    td3.demos.bc_alpha = f64::NAN;
    assert!(td3.validate().is_err());
}

#[test]
fn a_from_scratch_run_of_two_envs_repeats_bit_for_bit_on_any_number_of_threads() {
    let mut config = tiny_of("scratch", Algo::Td3, Curriculum::LandAcl);
    // No teacher: no demonstrations, no cloning, no relabelling.
    assert_eq!(config.demos, Demos::default());
    config.schedule.envs = 2;
    config.schedule.normalize_observations = true;
    // 3-step returns, folded per env while the two envs' episodes interleave.
    config.schedule.n_step = 3;
    config.episodes = 3;
    config.schedule.batch_size = 16;
    config.schedule.random_steps = 10;
    config.land_acl.test_every = 2;
    config.schedule.env_threads = 1;
    let one = run(&config);
    config.schedule.env_threads = 2;
    let two = run(&config);
    assert_eq!(format!("{one:?}"), format!("{two:?}"));
    let train: Vec<_> = one.iter().filter(|r| r.phase == Phase::Train).collect();
    assert_eq!(train.len(), 3);
    assert!(train.iter().all(|r| r.critic_loss.is_finite()));
    assert_eq!(one.iter().filter(|r| r.phase == Phase::Test).count(), 1);
}

#[test]
fn updates_in_flight_move_the_actor_within_an_episode_and_repeat_bit_for_bit() {
    let mut config = tiny_of("scratch", Algo::Td3, Curriculum::None);
    assert_eq!(
        config.env.layout,
        lvs::layout::ObservationLayout::Lvs9AltVelHistory
    );
    config.schedule.random_steps = 0;
    config.schedule.batch_size = 8;
    config.schedule.updates_during_episode = false;
    let at_the_end = run(&config);
    config.schedule.updates_during_episode = true;
    let in_flight = run(&config);
    assert_eq!(format!("{in_flight:?}"), format!("{:?}", run(&config)));
    assert!(in_flight.iter().all(|r| r.critic_loss.is_finite()));
    // The first episode starts with the same actor; updated in flight, it flies otherwise.
    let first = |r: &[EpisodeRecord]| (r[0].episode_return, r[0].steps);
    assert_ne!(first(&at_the_end), first(&in_flight));
}

#[test]
fn no_update_runs_before_the_replay_holds_learning_starts_transitions() {
    let mut config = tiny_of("scratch", Algo::Td3, Curriculum::None);
    config.schedule.random_steps = 0;
    config.schedule.batch_size = 8;
    config.schedule.updates_during_episode = true;
    let updated = run(&config);
    // Two 2 s episodes hold 40 transitions at most: none of them trains.
    config.schedule.learning_starts = 1_000;
    let waiting = run(&config);
    assert!(updated.iter().all(|r| r.critic_loss.is_finite()));
    assert!(
        waiting.iter().all(|r| r.critic_loss.is_nan()),
        "{waiting:?}"
    );
    config.schedule.updates_during_episode = false;
    let at_the_end = run(&config);
    assert!(at_the_end.iter().all(|r| r.critic_loss.is_nan()));
    // The untrained actor flies both episodes, in flight or not.
    let flights = |r: &[EpisodeRecord]| {
        r.iter()
            .map(|e| (e.episode_return, e.steps))
            .collect::<Vec<_>>()
    };
    assert_eq!(flights(&waiting), flights(&at_the_end));
    assert_ne!(flights(&waiting), flights(&updated));
}

#[test]
fn a_reward_scale_changes_what_the_critics_learn_but_not_the_logged_returns() {
    let mut config = tiny_of("scratch", Algo::Td3, Curriculum::None);
    config.schedule.random_steps = 1_000; // both episodes fly the same warm-up actions
    let plain = run(&config);
    config.schedule.reward_scale = 0.01;
    let scaled = run(&config);
    let returns = |r: &[EpisodeRecord]| r.iter().map(|e| e.episode_return).collect::<Vec<_>>();
    assert_eq!(returns(&plain), returns(&scaled));
    assert_ne!(plain[0].critic_loss, scaled[0].critic_loss);
    assert!(scaled[0].critic_loss < plain[0].critic_loss);
}

#[test]
fn a_policy_selection_validates_snapshots_beside_training_and_exports_the_chosen_one() {
    let mut config = tiny_of("scratch", Algo::Td3, Curriculum::LandAcl);
    config.episodes = 3;
    config.schedule.batch_size = 16;
    config.schedule.random_steps = 10;
    config.selection.every = 2;
    config.selection.from = 1;
    config.selection.flights = 2;
    let mut trial = Trial::new(&config, 0).unwrap();
    let mut with = Vec::new();
    while !trial.finished() {
        with.extend(trial.next_episode().unwrap());
    }
    let selected = trial.into_policy().unwrap();
    // Episode 2 is due, and the last actor is always a candidate.
    let episodes: Vec<usize> = selected.snapshots.iter().map(|(v, _)| v.episode).collect();
    assert_eq!(episodes, [2, 3]);
    assert!(selected.snapshots.iter().all(|(v, _)| v.flights == 2));
    let best = selected
        .snapshots
        .iter()
        .map(|(v, _)| *v)
        .reduce(|best, v| if v.beats(&best) { v } else { best })
        .unwrap();
    assert_eq!(selected.chosen.map(|c| c.episode), Some(best.episode));

    // The validations do not touch the training: the same records without them, and the
    // chosen actor is the one a run stopped at its episode ends with.
    config.selection = Default::default();
    assert_eq!(format!("{with:?}"), format!("{:?}", run(&config)));
    config.episodes = best.episode;
    let mut stopped = Trial::new(&config, 0).unwrap();
    while !stopped.finished() {
        stopped.next_episode().unwrap();
    }
    let stopped = stopped.into_policy().unwrap();
    assert_eq!(stopped.mlp, selected.mlp);
    assert!(stopped.snapshots.is_empty() && stopped.chosen.is_none());
    let (_, kept) = &selected.snapshots[episodes.iter().position(|&e| e == best.episode).unwrap()];
    assert_eq!(kept, &stopped.mlp, "every snapshot is kept as it was");

    config.selection.every = 10;
    config.selection.flights = 1;
    let err = Trial::new(&config, 0).err().unwrap().to_string();
    assert!(err.contains("select_flights"), "{err}");
    config.selection.flights = 4;
    config.selection.scenarios = vec!["basic".into(), "nowhere.toml".into()];
    let err = Trial::new(&config, 0).err().unwrap().to_string();
    assert!(
        err.starts_with("selection: ") && err.contains("nowhere.toml"),
        "{err}"
    );
}

#[test]
fn a_run_started_from_a_checkpoint_starts_with_its_networks() {
    let mut config = tiny_of("scratch", Algo::Td3, Curriculum::LandAcl);
    config.schedule.batch_size = 16;
    config.schedule.random_steps = 10;
    let mut trained = Trial::new(&config, 0).unwrap();
    while !trained.finished() {
        trained.next_episode().unwrap();
    }
    let dir = std::env::temp_dir().join(format!("train-init-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let checkpoint = dir.join("checkpoint-trial0.safetensors");
    trained.learner().varmap().save(&checkpoint).unwrap();
    let actor = trained.learner().policy_mlp().unwrap();

    // Another seed, started from the checkpoint: the trained actor, not its own draws.
    let mut other = config.clone();
    other.seed = 7;
    let fresh = Trial::new(&other, 0)
        .unwrap()
        .learner()
        .policy_mlp()
        .unwrap();
    assert_ne!(fresh, actor);
    other.init = Some(checkpoint.clone());
    let started = Trial::new(&other, 0).unwrap();
    assert_eq!(started.learner().policy_mlp().unwrap(), actor);

    // Networks of another shape, a missing file and a normalised run are refused in one line.
    let mut wider = other.clone();
    wider.td3.hidden = vec![32, 32];
    let err = Trial::new(&wider, 0).err().unwrap().to_string();
    assert!(
        err.starts_with("cannot start from checkpoint") && err.contains("checkpoint-trial0"),
        "{err}"
    );
    let mut missing = other.clone();
    missing.init = Some(dir.join("nowhere.safetensors"));
    let err = Trial::new(&missing, 0).err().unwrap().to_string();
    assert!(
        err.contains("nowhere.safetensors") && !err.contains('\n'),
        "{err}"
    );
    let mut normalised = other;
    normalised.schedule.normalize_observations = true;
    let err = Trial::new(&normalised, 0).err().unwrap().to_string();
    assert!(err.contains("normalisation"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
