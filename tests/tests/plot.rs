//! `keel plot`: a recorded lockstep walk drawn into PNG files, decoded here with the `png`
//! crate. The top view must show the CoM, ZMP and capture point in their colours, stretched
//! along the walking direction (x runs left to right at equal scale on both axes, so a walk
//! forward is a long, flat trace); the time series and the latency histograms must carry
//! their series. A file that is not MCAP is an error that names it.

use std::path::Path;

/// An RGB image: width, height, pixels row by row.
struct Image {
    width: usize,
    height: usize,
    rgb: Vec<[u8; 3]>,
}

fn decode(path: &Path) -> Image {
    let file = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut reader = png::Decoder::new(std::io::BufReader::new(file))
        .read_info()
        .expect("a PNG header");
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).expect("a PNG frame");
    let channels = info.color_type.samples();
    assert!(
        info.bit_depth == png::BitDepth::Eight && channels >= 3,
        "{}: {:?} {:?}",
        path.display(),
        info.color_type,
        info.bit_depth
    );
    let rgb = buf[..info.buffer_size()]
        .chunks(channels)
        .map(|p| [p[0], p[1], p[2]])
        .collect();
    Image {
        width: info.width as usize,
        height: info.height as usize,
        rgb,
    }
}

impl Image {
    /// How many pixels have exactly this colour.
    fn count(&self, c: [u8; 3]) -> usize {
        self.rgb.iter().filter(|&&p| p == c).count()
    }
    /// How many columns and how many rows hold at least one pixel of this colour.
    fn extent(&self, c: [u8; 3]) -> (usize, usize) {
        let mut cols = vec![false; self.width];
        let mut rows = vec![false; self.height];
        for (i, p) in self.rgb.iter().enumerate() {
            if *p == c {
                cols[i % self.width] = true;
                rows[i / self.width] = true;
            }
        }
        let n = |v: Vec<bool>| v.into_iter().filter(|&b| b).count();
        (n(cols), n(rows))
    }
}

const COM: [u8; 3] = [30, 60, 200];
const ZMP: [u8; 3] = [220, 120, 0];
const CAPTURE_POINT: [u8; 3] = [0, 150, 0];

#[test]
fn a_recorded_walk_plots_its_traces_from_above_and_over_time() {
    let dir = std::env::temp_dir().join(keel_tests::unique_instance("plot"));
    std::fs::create_dir_all(&dir).unwrap();
    let mcap = dir.join("walk.mcap");
    let scenario = keel_tests::scenario_text(
        "plot",
        "[[command]]\nat_s = 0.5\nvx = 0.3\n\n[[command]]\nat_s = 4.5\nvx = 0.0\n",
    );
    let run = keel_tests::keel_sim(
        "plot",
        &[
            "--lockstep",
            "--bus",
            "shm",
            "--duration",
            "6",
            "--scenario",
            scenario.to_str().unwrap(),
            "--record",
            mcap.to_str().unwrap(),
        ],
    );
    assert!(!run.bool("fell"), "{}", run.report);
    let walked_m = run.report["final_com_m"][0].as_f64().unwrap();
    assert!(walked_m > 0.8, "{}", run.report);
    let out = keel_tests::keel()
        .arg("plot")
        .arg(&mcap)
        .arg("--out")
        .arg(&dir)
        .arg("--json")
        .output()
        .expect("run keel plot");
    assert!(
        out.status.success(),
        "keel plot failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let listed: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert_eq!(listed["files"].as_array().unwrap().len(), 3, "{listed}");

    let top = decode(&dir.join("topview.png"));
    assert_eq!((top.width, top.height), (900, 900));
    for (name, c) in [("CoM", COM), ("ZMP", ZMP), ("capture point", CAPTURE_POINT)] {
        assert!(top.count(c) > 200, "{name}: {} pixels", top.count(c));
    }
    // About 1 m forward against a few cm of sway: the CoM trace is long and flat.
    let (cols, rows) = top.extent(COM);
    assert!(
        cols > 400 && cols > 4 * rows,
        "the CoM trace spans {cols} columns and {rows} rows"
    );
    assert!(top.count([0, 0, 0]) > 1000, "no soles drawn");

    let series = decode(&dir.join("timeseries.png"));
    assert_eq!((series.width, series.height), (1200, 1000));
    assert!(series.count(COM) > 500 && series.count(ZMP) > 500);
    let latency = decode(&dir.join("latency.png"));
    let white = latency.count([255, 255, 255]);
    assert!(
        white < latency.width * latency.height * 97 / 100,
        "the latency plot is blank"
    );

    std::fs::write(dir.join("not.mcap"), b"not an mcap file").unwrap();
    let bad = keel_tests::keel()
        .arg("plot")
        .arg(dir.join("not.mcap"))
        .arg("--out")
        .arg(&dir)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && err.contains("not.mcap"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
