//! `focusd calibrate-settle` on the simulator: it must measure the frames the simulated lens
//! needs and write them into the config, keeping the rest of the file.

use std::process::Command;

use focusd_test_support::{bin, TestEnv};

fn calibrate(env: &TestEnv, lens_settle: u32) -> (String, String) {
    let path = env.dir.join(format!("settle-{lens_settle}.toml"));
    std::fs::write(
        &path,
        format!(
            "# robot 7\n[sim]\nlens-settle-frames = {lens_settle}\nrealtime = false\n\
             [sweep]\nslices = 6\nsettle-frames = 9\n"
        ),
    )
    .expect("write config");
    let out = Command::new(bin("focusd"))
        .args([
            "calibrate-settle",
            "--size",
            "160x120",
            "--write",
            "--config",
        ])
        .arg(&path)
        .output()
        .expect("run focusd");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        std::fs::read_to_string(&path).expect("read config back"),
    )
}

#[test]
fn calibrate_settle_recovers_the_simulated_lens() {
    let env = TestEnv::new("settle");
    for n in [0u32, 2] {
        let (stdout, written) = calibrate(&env, n);
        assert!(
            stdout.contains(&format!("settle-frames = {n} ")),
            "{stdout}"
        );
        assert!(
            written.contains(&format!("settle-frames = {n}\n")),
            "{written}"
        );
        assert!(
            written.starts_with("# robot 7\n"),
            "comments kept: {written}"
        );
        assert!(written.contains(&format!("lens-settle-frames = {n}")));
    }
}
