//! CLI: output shape and bad parameters (one line on stderr, exit code 2).

use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_grid_sim"))
}

#[test]
fn bad_parameters_exit_2_with_one_line() {
    let cases: &[&[&str]] = &[
        &["run", "--gamma", "1.5"],
        &["run", "--gamma", "-0.1"],
        &["run", "--flow", "-5"],
        &["run", "--grid", "0x0"],
        &["run", "--t-min", "0.5"],
        &["run", "--controller", "foo"],
        &["run", "--rules", "nope"],
        &["run", "--flow", "abc"],
        &["run", "--grid", "3by3"],
        &["sweep", "--gammas", "0.1,2", "--out", "-"],
        &["sweep", "--flows", "x:y", "--out", "-"],
        &["bogus"],
        &[],
        &["run", "--seeds", "3", "--seed", "2"],
        &["run", "--tau", "2"],
        &["run", "--seeds", "0"],
    ];
    for args in cases {
        let out = bin().args(*args).output().unwrap();
        assert_eq!(out.status.code(), Some(2), "{:?}", args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(err.trim_end().lines().count(), 1, "{:?}: {:?}", args, err);
        assert!(out.stdout.is_empty(), "{:?}", args);
    }
    let out = bin().args(["run", "--gamma", "1.5"]).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("gamma"));
}

#[test]
fn run_json_has_the_specified_keys() {
    let out = bin()
        .args([
            "run",
            "--grid",
            "3x3",
            "--controller",
            "max-pressure",
            "--flow",
            "100",
            "--seeds",
            "2",
            "--rules",
            "reference",
            "--format",
            "json",
        ])
        .output()
        .unwrap();
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for k in ["config", "seeds", "metrics", "per_seed", "wall_s"] {
        assert!(v.get(k).is_some(), "missing {}", k);
    }
    let m = &v["metrics"];
    for g in ["all", "entitled", "non_entitled"] {
        for s in ["mean", "median"] {
            assert!(m["delay_s_per_km"][g][s].is_number(), "{} {}", g, s);
        }
    }
    for k in [
        "passages_per_h",
        "outflow_veh_per_h",
        "completion_rate",
        "mean_queue_veh",
        "total_travel_time_s",
        "phase_switches_per_intersection_h",
        "mean_green_s",
        "mean_red_s",
        "max_red_s",
        "vehicles_spawned",
        "vehicles_completed",
    ] {
        assert!(m[k].is_number(), "missing metric {}", k);
    }
    assert_eq!(v["seeds"].as_array().unwrap().len(), 2);
    assert_eq!(v["per_seed"].as_array().unwrap().len(), 2);
    // unset timing defaults to the reference optimum of the flow (100 veh/h: t_min 3, t_auc 5)
    assert_eq!(v["config"]["t_min_s"], 3.0);
    assert_eq!(v["config"]["t_auc_s"], 5.0);
}

#[test]
fn sweep_writes_delay_table() {
    let out = bin()
        .args([
            "sweep",
            "--flows",
            "100",
            "--gammas",
            "0.2",
            "--taus",
            "0.8",
            "--seeds",
            "2",
            "--duration",
            "1200",
            "--out",
            "-",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = s.lines().collect();
    assert_eq!(lines[0], "flow_veh_h,gamma,tau,pp_median_delay_s_per_km,npp_median_delay_s_per_km,all_median_delay_s_per_km,passages_per_h,completed_per_h");
    assert_eq!(lines.len(), 3, "{}", s);
    assert!(lines[1].starts_with("100,0,0,"));
    assert!(lines[2].starts_with("100,0.2,0.8,"));
}

/// `--first-seed K --seeds N` runs seeds K..K+N-1 (held-out evaluation), each the same run as
/// `--seed` alone.
#[test]
fn first_seed_runs_held_out_seeds() {
    let run = |args: &[&str]| -> serde_json::Value {
        let out = bin()
            .args([
                "run",
                "--flow",
                "100",
                "--duration",
                "600",
                "--warmup",
                "60",
            ])
            .args(args)
            .output()
            .unwrap();
        assert!(out.status.success(), "{:?}", args);
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let many = run(&["--seeds", "2", "--first-seed", "101"]);
    let seeds: Vec<u64> = many["per_seed"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["seed"].as_u64().unwrap())
        .collect();
    assert_eq!(seeds, vec![101, 102]);
    let one = run(&["--seed", "102"]);
    assert_eq!(
        many["per_seed"][1]["metrics"],
        one["per_seed"][0]["metrics"]
    );
}
