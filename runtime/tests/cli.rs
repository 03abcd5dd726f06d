//! The `lockstep` binary's command line. (Its runs are tested in
//! `tests/integration/lockstep.rs`; this test also makes `cargo test
//! --workspace` build the binary those tests call.)

use std::process::Command;

#[test]
fn a_missing_config_is_one_error_line_naming_the_file() {
    let out = Command::new(env!("CARGO_BIN_EXE_lockstep"))
        .args(["--config", "no-such-config.toml", "--steps", "1"])
        .output()
        .expect("lockstep runs");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.starts_with("lockstep: error: ") && err.contains("no-such-config.toml"),
        "{err}"
    );
}
