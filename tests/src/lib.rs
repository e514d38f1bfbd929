//! Helpers for Keel's integration tests, which run the real binaries: finding them, giving each
//! run its own shared-memory instance, running `keel sim --json`, and keeping simulations from
//! disturbing each other. Lockstep simulations may run side by side (each claims a core of its
//! own, and their results do not depend on the machine's load); a real-time simulation, or a
//! VM, runs alone.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicU32, Ordering};

/// Directory holding `keel`, `keel-plant`, `keel-hal` and `keel-controller` (the profile
/// directory the test binary itself was built into). `scripts/test` builds them first.
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let deps = exe.parent().expect("deps dir");
    let dir = deps.parent().expect("profile dir").to_path_buf();
    for b in ["keel", "keel-plant", "keel-hal", "keel-controller"] {
        assert!(
            dir.join(b).exists(),
            "{} missing: build the binaries first (scripts/test does: cargo build --workspace --release --bins)",
            dir.join(b).display()
        );
    }
    dir
}

/// The workspace root.
pub fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ sits in the workspace")
        .to_path_buf()
}

/// The Python of a venv under `target/<name>` holding the PyPI package `requirement`; `probe`
/// is a Python statement that succeeds once it is installed. Made on first use; panics with
/// pip's own words when the package cannot be had.
pub fn python_venv(name: &str, requirement: &str, probe: &str) -> PathBuf {
    let venv = workspace().join("target").join(name);
    let py = venv.join("bin/python");
    let ok = |py: &Path| {
        Command::new(py)
            .args(["-c", probe])
            .output()
            .is_ok_and(|o| o.status.success())
    };
    if py.exists() && ok(&py) {
        return py;
    }
    let out = Command::new("python3")
        .args(["-m", "venv"])
        .arg(&venv)
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "python3 -m venv {} failed: {}",
        venv.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let out = Command::new(venv.join("bin/pip"))
        .args(["install", "--quiet", requirement])
        .output()
        .expect("pip runs");
    assert!(
        out.status.success() && ok(&py),
        "pip install {requirement} (PyPI) into {} failed:\n{}{}",
        venv.display(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    py
}

/// Path of one Keel binary.
pub fn bin(name: &str) -> PathBuf {
    bin_dir().join(name)
}

/// A shared-memory instance name unique to this test process and call. Its files are removed
/// when the test process exits: many tests kill `keel sim` or a daemon with SIGKILL, which
/// leaves the instance's rings and iceoryx2 files behind (hundreds of megabytes of `/dev/shm`
/// per suite run otherwise).
pub fn unique_instance(tag: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    static AT_EXIT: std::sync::Once = std::sync::Once::new();
    let n = N.fetch_add(1, Ordering::Relaxed);
    let tag: String = tag
        .chars()
        .filter(|c| c.is_ascii_alphanumeric())
        .take(10)
        .collect();
    let instance = format!("t{}{}x{}", tag, std::process::id(), n);
    INSTANCES
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .push(instance.clone());
    AT_EXIT.call_once(|| {
        // SAFETY: registers a plain function; it runs once, at exit.
        unsafe { libc::atexit(remove_test_instances) };
    });
    instance
}

/// Instances [`unique_instance`] gave out in this process.
static INSTANCES: std::sync::Mutex<Vec<String>> = std::sync::Mutex::new(Vec::new());

extern "C" fn remove_test_instances() {
    let list = INSTANCES.lock().unwrap_or_else(|e| e.into_inner());
    for instance in list.iter() {
        remove_instance_files(instance);
    }
}

/// Removes what a run of `instance` leaves in `/dev/shm` (rings, iceoryx2 segments and its
/// node counter), its iceoryx2 service files in `/tmp/iceoryx2/services`, and the node records
/// of its processes in `/tmp/iceoryx2/nodes` (a node's monitor files, and the directory of a
/// node's tags when every tag in it is this instance's). Call it once the instance's processes
/// are gone.
pub fn remove_instance_files(instance: &str) {
    let prefix = format!("keel_{instance}_");
    let ours = |e: &std::fs::DirEntry| e.file_name().to_string_lossy().starts_with(&prefix);
    for dir in ["/dev/shm", "/tmp/iceoryx2/services", "/tmp/iceoryx2/nodes"] {
        for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            if ours(&e) {
                let _ = std::fs::remove_file(e.path());
            } else if dir.ends_with("nodes") && e.path().is_dir() {
                let tags: Vec<_> = std::fs::read_dir(e.path())
                    .into_iter()
                    .flatten()
                    .flatten()
                    .collect();
                if !tags.is_empty() && tags.iter().all(&ours) {
                    for t in &tags {
                        let _ = std::fs::remove_file(t.path());
                    }
                    let _ = std::fs::remove_dir(e.path());
                }
            }
        }
    }
}

/// Holds the machine-wide simulation lock while alive.
pub struct SimLock {
    _file: std::fs::File,
}

fn lock(op: libc::c_int) -> SimLock {
    file_lock("keel-sim-tests.lock", op)
}

fn file_lock(name: &str, op: libc::c_int) -> SimLock {
    use std::os::fd::AsRawFd;
    let path = bin_dir().join(name);
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .expect("lock file");
    // SAFETY: flock on a descriptor we own.
    let r = unsafe { libc::flock(file.as_raw_fd(), op) };
    assert_eq!(r, 0, "flock {}", path.display());
    SimLock { _file: file }
}

/// Takes the simulation lock exclusively (a real-time simulation, a VM, a load test), waiting
/// for every other simulation test to finish first.
pub fn sim_lock() -> SimLock {
    lock(libc::LOCK_EX)
}

/// Takes the simulation lock shared: lockstep simulations run side by side, but never beside
/// a test that holds it exclusively.
pub fn lockstep_lock() -> SimLock {
    lock(libc::LOCK_SH)
}

/// Builds the robot computer's package with `scripts/build-deb --no-build`, from the release
/// binaries the suite runs, and returns its path. One build at a time: the script rewrites
/// `target/release/deb-assets` and `target/debian`.
pub fn build_deb() -> PathBuf {
    let _lock = file_lock("keel-build-deb.lock", libc::LOCK_EX);
    let root = workspace();
    let out = Command::new(root.join("scripts/build-deb"))
        .arg("--no-build")
        .current_dir(&root)
        .output()
        .expect("run scripts/build-deb");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "scripts/build-deb failed:\n{stderr}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let deb = root.join(stdout.trim().lines().last().unwrap_or_default());
    assert!(deb.is_file(), "scripts/build-deb made no {}", deb.display());
    deb
}

/// `keel` as the tests run it: the binaries are built before the tests start (`scripts/test`),
/// so `keel sim` need not check them with cargo on every run.
pub fn keel() -> Command {
    let mut c = Command::new(bin("keel"));
    c.env("KEEL_NO_DAEMON_BUILD", "1");
    c
}

/// A scenario file from `tests/scenarios/`.
pub fn scenario(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios")
        .join(name)
}

/// `keel sim --bus shm --instance <instance>` plus `args`, not yet started.
pub fn sim_command(instance: &str, args: &[&str]) -> Command {
    let mut c = keel();
    c.args(["sim", "--bus", "shm", "--instance", instance])
        .args(args);
    c
}

/// A lockstep `keel sim --json` of 150 simulated seconds (about 10 s of wall time) for a
/// program that drives it from outside, as a teleop does: lockstep, because a real-time one on
/// a shared test machine may miss deadlines, and with the command timeout stretched to 5 s of
/// simulated time to match 10 Hz re-sends at about 15 times real time. Its stdout (the report)
/// and stderr are piped.
pub fn spawn_teleop_sim(instance: &str) -> std::process::Child {
    sim_command(instance, &["--lockstep", "--duration", "150", "--json"])
        .args(["--set", "controller.walking.command_timeout_s=5"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("start keel sim")
}

/// A `keel sim --lockstep` of 3600 simulated seconds, long enough to outlast any test that
/// attaches to it however fast lockstep runs; killed (and waited for) when dropped.
pub struct EndlessSim(std::process::Child);

impl EndlessSim {
    /// Starts it on `instance`, its output discarded.
    pub fn start(instance: &str) -> Self {
        Self(
            keel()
                .args(["sim", "--lockstep", "--duration", "3600", "--json"])
                .args(["--instance", instance])
                .stdout(std::process::Stdio::null())
                .stderr(std::process::Stdio::null())
                .spawn()
                .expect("start keel sim"),
        )
    }
}

impl Drop for EndlessSim {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Writes a scenario text to a temp file and returns its path.
pub fn scenario_text(tag: &str, text: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("keel-scenario-{}.toml", unique_instance(tag)));
    std::fs::write(&p, text).expect("write scenario");
    p
}

/// Output of one `keel sim --json` run.
#[derive(Debug)]
pub struct SimRun {
    /// The JSON report.
    pub report: serde_json::Value,
    /// Wall time of the whole command, s.
    pub wall_s: f64,
    /// stderr of `keel`.
    pub stderr: String,
}

impl SimRun {
    /// A numeric field of the report (panics with the report when absent).
    pub fn f64(&self, key: &str) -> f64 {
        self.report[key]
            .as_f64()
            .unwrap_or_else(|| panic!("field `{key}` missing or not a number in {}", self.report))
    }
    /// A boolean field.
    pub fn bool(&self, key: &str) -> bool {
        self.report[key]
            .as_bool()
            .unwrap_or_else(|| panic!("field `{key}` missing or not a bool in {}", self.report))
    }
}

/// Runs `keel sim --json` with `args` under the simulation lock (shared in lockstep, exclusive
/// in real time); panics with the output when it fails.
pub fn keel_sim(tag: &str, args: &[&str]) -> SimRun {
    let _lock = if args.contains(&"--lockstep") {
        lockstep_lock()
    } else {
        sim_lock()
    };
    keel_sim_unlocked(tag, args)
}

/// `keel sim --lockstep --bus shm --duration <s> --scenario tests/scenarios/<file>` plus
/// `extra`, through [`keel_sim`].
pub fn sim_scenario(file: &str, duration_s: f64, extra: &[&str]) -> SimRun {
    let path = scenario(file);
    let d = duration_s.to_string();
    let mut args = vec![
        "--lockstep",
        "--bus",
        "shm",
        "--duration",
        &d,
        "--scenario",
        path.to_str().expect("a UTF-8 path"),
    ];
    args.extend_from_slice(extra);
    keel_sim(file, &args)
}

/// [`keel_sim`] for a caller that holds the simulation lock already.
pub fn keel_sim_unlocked(tag: &str, args: &[&str]) -> SimRun {
    let instance = unique_instance(tag);
    let t0 = std::time::Instant::now();
    let out = keel()
        .arg("sim")
        .args(args)
        .args(["--json", "--instance", &instance])
        .output()
        .expect("run keel");
    let wall_s = t0.elapsed().as_secs_f64();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(
        out.status.success(),
        "keel sim {args:?} failed ({}):\nstdout: {stdout}\nstderr: {stderr}",
        out.status
    );
    let report: serde_json::Value = serde_json::from_str(stdout.trim())
        .unwrap_or_else(|e| panic!("keel sim printed no JSON ({e}):\n{stdout}\nstderr: {stderr}"));
    SimRun {
        report,
        wall_s,
        stderr,
    }
}
