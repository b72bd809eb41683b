//! The city's time zone through the real binary: a bad `PP_CITY_TZ` stops start-up with a
//! message naming the variable.

use std::process::Command;

#[test]
fn a_bad_city_time_zone_stops_start_up_with_a_clear_message() {
    let out = Command::new(e2e::backend_binary())
        .arg("migrate")
        .env_clear()
        .envs(std::env::vars().filter(|(k, _)| k == "PATH" || k == "HOME" || k == "TMPDIR"))
        .env("PP_CITY_TZ", "Mars/Olympus_Mons")
        .env("DATABASE_URL", "postgres://nobody@127.0.0.1:1/none")
        .output()
        .expect("run backend");
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("configuration error: PP_CITY_TZ: unknown time zone \"Mars/Olympus_Mons\""),
        "{err}"
    );
}
