//! The robot computer's package: `scripts/build-deb` (cargo-deb, fetched into a per-user cache
//! on first use) builds a .deb from the release binaries, and `dpkg-deb` finds in it the four
//! binaries, the systemd units, the tmpfiles and sysusers entries, /etc/keel/robot.toml as a
//! conffile, man pages, completions and the maintainer scripts that create the keel user.
//! Slow on a fresh machine (installing cargo-deb takes about two minutes), a few seconds after.

use std::process::Command;

#[test]
fn build_deb_packages_binaries_units_config_and_docs() {
    if Command::new("dpkg-deb").arg("--version").output().is_err() {
        eprintln!("SKIPPED: dpkg-deb is not installed on this machine");
        return;
    }
    // From the release binaries the suite runs (built first by scripts/test).
    let deb = keel_tests::build_deb();

    let contents = Command::new("dpkg-deb")
        .arg("-c")
        .arg(&deb)
        .output()
        .unwrap();
    let contents = String::from_utf8_lossy(&contents.stdout);
    let files: Vec<(&str, &str)> = contents
        .lines()
        .filter_map(|l| {
            let cols: Vec<&str> = l.split_whitespace().collect();
            Some((cols.first().copied()?, cols.last()?.trim_start_matches('.')))
        })
        .collect();
    let has = |path: &str| {
        files
            .iter()
            .find(|(_, p)| *p == path)
            .map(|(mode, _)| *mode)
    };
    for b in ["keel", "keel-hal", "keel-controller", "keel-plant"] {
        let mode = has(&format!("/usr/bin/{b}")).unwrap_or_else(|| panic!("no {b}:\n{contents}"));
        assert_eq!(mode, "-rwxr-xr-x", "{b}");
        assert!(
            has(&format!("/usr/share/man/man1/{b}.1.gz")).is_some(),
            "no man page for {b}"
        );
        assert!(has(&format!("/usr/share/bash-completion/completions/{b}")).is_some());
        assert!(has(&format!("/usr/share/zsh/vendor-completions/_{b}")).is_some());
        assert!(has(&format!("/usr/share/fish/vendor_completions.d/{b}.fish")).is_some());
    }
    for path in [
        "/lib/systemd/system/keel-hal.service",
        "/lib/systemd/system/keel-controller.service",
        "/lib/systemd/system/keel-plant.service",
        "/usr/lib/tmpfiles.d/keel.conf",
        "/usr/lib/sysusers.d/keel.conf",
        "/etc/keel/robot.toml",
        "/usr/share/man/man1/keel-doctor.1.gz",
    ] {
        assert!(has(path).is_some(), "no {path}:\n{contents}");
    }

    let info = Command::new("dpkg-deb")
        .arg("-I")
        .arg(&deb)
        .output()
        .unwrap();
    let info = String::from_utf8_lossy(&info.stdout);
    assert!(info.contains("Package: keel"), "{info}");
    for script in ["postinst", "prerm", "postrm", "conffiles"] {
        assert!(info.contains(script), "no {script}:\n{info}");
    }
    let field = |name: &str| {
        let out = Command::new("dpkg-deb")
            .args(["--ctrl-tarfile"])
            .arg(&deb)
            .output()
            .unwrap();
        let tar = Command::new("tar")
            .args(["-xO", &format!("./{name}")])
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        use std::io::Write;
        tar.stdin.as_ref().unwrap().write_all(&out.stdout).unwrap();
        let o = tar.wait_with_output().unwrap();
        String::from_utf8_lossy(&o.stdout).to_string()
    };
    assert_eq!(field("conffiles").trim(), "/etc/keel/robot.toml");
    let postinst = field("postinst");
    assert!(postinst.contains("adduser --system --group"), "{postinst}");
    assert!(
        !postinst.contains("systemctl enable"),
        "units must not start on install"
    );
    // The conffile is the shipped robot example, which requires real time.
    let shipped =
        std::fs::read_to_string(keel_tests::workspace().join("config/robot-example.toml")).unwrap();
    assert!(shipped.contains("required = true"));
}
