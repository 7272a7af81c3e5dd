//! `tspose pose` against the independent Python implementation of the paper's model
//! (tests/reference/gao2016_model.py), and its handling of bad input.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn tspose() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tspose"))
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("tspose-pose-cli-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn run_pose(cal: &Path, obs: &Path) -> Output {
    tspose()
        .args(["pose", "--calibration"])
        .arg(cal)
        .arg("--input")
        .arg(obs)
        .output()
        .unwrap()
}

fn random_calibration(rng: &mut ChaCha8Rng) -> String {
    let ax = rng.random_range(2500.0..8000.0);
    let (width, height) = (rng.random_range(640..2048), rng.random_range(480..1536));
    // The principal point on the sensor (the loader's rule).
    let u0 = f64::from(width) * rng.random_range(0.25..0.75);
    let v0 = f64::from(height) * rng.random_range(0.25..0.75);
    format!(
        "[camera]\nwidth_px = {width}\nheight_px = {height}\nax_px = {ax}\nay_px = {}\nu0_px = {u0}\nv0_px = {v0}\nk1 = {}\nk2 = {}\n\n\
         [camera_to_sensor]\ntheta_x_deg = {}\ntheta_y_deg = {}\ntheta_z_deg = {}\n\n[inclinometer]\nrange_deg = {}\n",
        ax * rng.random_range(0.97..1.03),
        rng.random_range(-0.2..0.2),
        rng.random_range(-1.5..1.5),
        rng.random_range(-180.0..180.0),
        rng.random_range(-89.0..89.0),
        rng.random_range(-180.0..180.0),
        rng.random_range(5.0..30.0),
    )
}

fn random_observations(rng: &mut ChaCha8Rng, rows: usize) -> String {
    let mut text = String::from("t_ns,hz_rad,zenith_rad,slope_distance_m,eta_rad,theta_rad,u_px,v_px\n");
    for i in 0..rows {
        let mut v: Vec<String> = vec![
            rng.random_range(0.0..std::f64::consts::TAU).to_string(),
            rng.random_range(0.5..2.6).to_string(),
            rng.random_range(0.5..400.0).to_string(),
            rng.random_range(-0.5..0.5).to_string(),
            rng.random_range(-0.5..0.5).to_string(),
            rng.random_range(-40.0..2100.0).to_string(),
            rng.random_range(-40.0..1600.0).to_string(),
        ];
        match i % 50 {
            7 => v[2] = "0".into(),
            13 => v[2] = "-2.5".into(),
            21 => v[4] = "NaN".into(),
            33 => v[5] = "inf".into(),
            _ => {}
        }
        text += &format!("{},{}\n", 1_000_000_000 + i as i64 * 10_000_000, v.join(","));
    }
    text
}

fn parse_output(text: &str) -> Vec<(String, Vec<f64>, String)> {
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("t_ns,x_m,y_m,z_m,roll_rad,pitch_rad,yaw_rad,status")
    );
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), 8, "{l}");
            (
                f[0].to_string(),
                f[1..7].iter().map(|x| x.parse::<f64>().unwrap()).collect(),
                f[7].to_string(),
            )
        })
        .collect()
}

fn angle_diff(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(std::f64::consts::TAU);
    d.min(std::f64::consts::TAU - d)
}

#[test]
fn agrees_with_independent_implementation() {
    let dir = scratch("reference");
    let mut rng = ChaCha8Rng::seed_from_u64(2016);
    let (mut compared, mut ok_rows) = (0, 0);
    for k in 0..25 {
        let cal = dir.join(format!("cal{k}.toml"));
        let obs = dir.join(format!("obs{k}.csv"));
        std::fs::write(&cal, random_calibration(&mut rng)).unwrap();
        std::fs::write(&obs, random_observations(&mut rng, 400)).unwrap();
        let ours = run_pose(&cal, &obs);
        assert!(ours.status.success(), "{}", String::from_utf8_lossy(&ours.stderr));
        let reference = Command::new("python3")
            .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/reference/gao2016_model.py"))
            .arg(&cal)
            .arg(&obs)
            .output()
            .expect("python3 runs the reference implementation");
        assert!(
            reference.status.success(),
            "{}",
            String::from_utf8_lossy(&reference.stderr)
        );
        let ours = parse_output(&String::from_utf8(ours.stdout).unwrap());
        let theirs = parse_output(&String::from_utf8(reference.stdout).unwrap());
        assert_eq!(ours.len(), theirs.len());
        for (a, b) in ours.iter().zip(&theirs) {
            assert_eq!(a.0, b.0, "t_ns kept");
            assert_eq!(a.2, b.2, "status of row t_ns {}", a.0);
            compared += 1;
            if a.2 == "ok" {
                ok_rows += 1;
                for i in 0..3 {
                    assert!(
                        (a.1[i] - b.1[i]).abs() < 1e-6,
                        "position {i}: {} vs {}",
                        a.1[i],
                        b.1[i]
                    );
                }
                for i in 3..6 {
                    assert!(
                        angle_diff(a.1[i], b.1[i]) < 1e-8,
                        "angle {i}: {} vs {}",
                        a.1[i],
                        b.1[i]
                    );
                }
            } else {
                assert!(a.1.iter().all(|v| v.is_nan()));
            }
        }
    }
    assert_eq!(compared, 25 * 400);
    assert!(ok_rows > 1000, "only {ok_rows} solvable rows were compared");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn output_parses_back_to_the_same_f64() {
    use tspose_model::*;
    let dir = scratch("exact");
    let cal = dir.join("paper.toml");
    std::fs::write(&cal, Calibration::paper().to_toml_string()).unwrap();
    let obs = dir.join("obs.csv");
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let text = random_observations(&mut rng, 300);
    std::fs::write(&obs, &text).unwrap();
    let out = run_pose(&cal, &obs);
    assert!(out.status.success());
    let rows = parse_output(&String::from_utf8(out.stdout).unwrap());
    for (line, row) in text.lines().skip(1).zip(&rows) {
        let f: Vec<f64> = line.split(',').skip(1).map(|x| x.parse().unwrap()).collect();
        let o = RawObservation {
            station: StationMeasurement {
                hz_rad: f[0],
                zenith_rad: f[1],
                slope_distance_m: f[2],
            },
            tilt: TiltReading {
                eta_rad: f[3],
                theta_rad: f[4],
            },
            spot: PixelPoint {
                u_px: f[5],
                v_px: f[6],
            },
        };
        match solve_pose(&o, &Calibration::paper()) {
            Ok(p) => {
                let exact = [
                    p.position_m.x,
                    p.position_m.y,
                    p.position_m.z,
                    p.roll_rad,
                    p.pitch_rad,
                    p.yaw_rad,
                ];
                assert_eq!(
                    row.1.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    exact.map(f64::to_bits).to_vec()
                );
            }
            Err(e) => assert_eq!(row.2, e.short_name()),
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn unsolvable_rows_keep_time_and_status() {
    let dir = scratch("unsolvable");
    let cal = dir.join("ideal.toml");
    std::fs::write(&cal, tspose_model::Calibration::ideal().to_toml_string()).unwrap();
    let obs = dir.join("obs.csv");
    std::fs::write(
        &obs,
        "t_ns,hz_rad,zenith_rad,slope_distance_m,eta_rad,theta_rad,u_px,v_px\n\
         1,0,1.5707963267948966,15,0,0,640,512\n\
         2,0,1.5707963267948966,0,0,0,640,512\n\
         3,0,1.5707963267948966,15,NaN,0,640,512\n\
         4,0,1.5707963267948966,15,0,inf,640,512\n\
         5,0,1.5707963267948966,15,0.3,0,640,512\n\
         6,0,1.5707963267948966,15,0,0,2000,512\n\
         7,0,1.5707963267948966,15,0,0,740,512\n",
    )
    .unwrap();
    let out = run_pose(&cal, &obs);
    assert!(out.status.success());
    let rows = parse_output(&String::from_utf8(out.stdout).unwrap());
    let status: Vec<&str> = rows.iter().map(|r| r.2.as_str()).collect();
    assert_eq!(
        status,
        [
            "ok",
            "invalid_distance",
            "non_finite_input",
            "non_finite_input",
            "tilt_out_of_range",
            "beam_outside_fov",
            "ok"
        ]
    );
    assert_eq!(
        rows.iter().map(|r| r.0.as_str()).collect::<Vec<_>>(),
        ["1", "2", "3", "4", "5", "6", "7"]
    );
    assert!(rows[1].1.iter().all(|v| v.is_nan()));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn malformed_input_stops_with_the_line() {
    let dir = scratch("malformed");
    let cal = dir.join("ideal.toml");
    std::fs::write(&cal, tspose_model::Calibration::ideal().to_toml_string()).unwrap();
    let header = "t_ns,hz_rad,zenith_rad,slope_distance_m,eta_rad,theta_rad,u_px,v_px\n";
    let good = "1,0,1.57,15,0,0,640,512\n";
    let cases = [
        (
            format!("{header}{good}1,0,1.57,15,0,0,640\n"),
            "line 3: expected 8 columns, found 7",
        ),
        (
            format!("{header}{good}{good}2,0,1.57,15,0,0,abc,512\n"),
            "line 4, column u_px: `abc` is not a number",
        ),
        (
            format!("{header}1.5,0,1.57,15,0,0,640,512\n"),
            "line 2, column t_ns: `1.5` is not an integer",
        ),
        (
            format!("t_ns,hz,zenith_rad\n{good}"),
            "line 1: expected the header",
        ),
        (String::new(), "empty file"),
        (
            format!("{header}{good}1,0,1.57,15,0,0,640,512,9\n"),
            "line 3: expected 8 columns, found 9",
        ),
    ];
    for (i, (text, message)) in cases.iter().enumerate() {
        let obs = dir.join(format!("bad{i}.csv"));
        std::fs::write(&obs, text).unwrap();
        let out = run_pose(&cal, &obs);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "case {i} should fail");
        assert!(stderr.contains(message), "case {i}: `{message}` not in {stderr}");
        assert!(out.stdout.is_empty(), "case {i}: no partial output on stdout");
    }
    let missing = run_pose(&cal, &dir.join("nope.csv"));
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("nope.csv"));
    std::fs::remove_dir_all(&dir).ok();
}

/// Each calibration text of `cases` stops `tspose pose` with an error naming its key and
/// prints no pose.
fn assert_each_refused_naming_its_key(dir: &Path, obs: &Path, cases: &[(String, &str)]) {
    for (i, (text, key)) in cases.iter().enumerate() {
        let cal = dir.join(format!("cal{i}.toml"));
        std::fs::write(&cal, text).unwrap();
        let out = run_pose(&cal, obs);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && stderr.contains(key),
            "case {i} (`{key}`): exit {:?}, stderr {stderr}, stdout {}",
            out.status.code(),
            String::from_utf8_lossy(&out.stdout)
        );
        assert!(out.stdout.is_empty(), "case {i}: no output");
    }
}

#[test]
fn bad_calibration_names_the_key() {
    let dir = scratch("badcal");
    let obs = dir.join("obs.csv");
    std::fs::write(
        &obs,
        "t_ns,hz_rad,zenith_rad,slope_distance_m,eta_rad,theta_rad,u_px,v_px\n",
    )
    .unwrap();
    let good = tspose_model::Calibration::paper().to_toml_string();
    let cases = [
        (good.replace("k1 = 0.039\n", ""), "k1"),
        (good.replace("ax_px = 4739.41", "ax_px = 0.0"), "camera.ax_px"),
        (good.replace("k2 = -1.106", "k2 = nan"), "camera.k2"),
        (
            good.replace("[inclinometer]", "[inclinometer]\nsigma_deg = 0.005"),
            "sigma_deg",
        ),
    ];
    assert_each_refused_naming_its_key(&dir, &obs, &cases);
    std::fs::remove_dir_all(&dir).ok();
}

const HEADER: &str = "t_ns,hz_rad,zenith_rad,slope_distance_m,eta_rad,theta_rad,u_px,v_px\n";

/// Issue 34, defect 14 (garbage accepted silently): a finite value no instrument reports stops
/// the run with its line and column, before any output.
#[test]
fn garbage_observation_is_rejected_with_line_and_column() {
    let dir = scratch("garbage-rows");
    let cal = dir.join("ideal.toml");
    std::fs::write(&cal, tspose_model::Calibration::ideal().to_toml_string()).unwrap();
    let good = "1,0,1.5707963267948966,15,0,0,640,512\n";
    let cases = [
        ("2,1e300,1.5707963267948966,15,0,0,640,512\n", "column hz_rad"),
        ("2,-13,1.5707963267948966,15,0,0,640,512\n", "column hz_rad"),
        (
            "2,0,1.5707963267948966,1e-300,0,0,640,512\n",
            "column slope_distance_m",
        ),
        (
            "2,0,1.5707963267948966,15000000,0,0,640,512\n",
            "column slope_distance_m",
        ),
        ("2,0,90,15,0,0,640,512\n", "column zenith_rad"),
        ("2,0,-0.01,15,0,0,640,512\n", "column zenith_rad"),
        ("2,0,1.5707963267948966,15,5,0,640,512\n", "column eta_rad"),
        ("2,0,1.5707963267948966,15,0,-1e300,640,512\n", "column theta_rad"),
    ];
    for (i, (row, column)) in cases.iter().enumerate() {
        let obs = dir.join(format!("garbage{i}.csv"));
        std::fs::write(&obs, format!("{HEADER}{good}{row}")).unwrap();
        let out = run_pose(&cal, &obs);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success(),
            "case {i} ({row}) accepted: {}",
            String::from_utf8_lossy(&out.stdout)
        );
        assert!(
            stderr.contains(&format!("line 3, {column}")),
            "case {i}: `line 3, {column}` not in {stderr}"
        );
        assert!(out.stdout.is_empty(), "case {i}: no partial output on stdout");
    }
    // The markers of a missing measurement keep their row status (README: the run goes on).
    let obs = dir.join("markers.csv");
    std::fs::write(
        &obs,
        format!(
            "{HEADER}{good}2,0,1.5707963267948966,0,0,0,640,512\n3,NaN,1.5707963267948966,15,0,0,640,512\n"
        ),
    )
    .unwrap();
    let out = run_pose(&cal, &obs);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let status: Vec<String> = parse_output(&String::from_utf8(out.stdout).unwrap())
        .into_iter()
        .map(|r| r.2)
        .collect();
    assert_eq!(status, ["ok", "invalid_distance", "non_finite_input"]);
    std::fs::remove_dir_all(&dir).ok();
}

/// Issue 34, defect 14: a calibration value outside what a camera or a mount can be is an error
/// naming its key, not a run of `no_convergence` rows that exits 0.
#[test]
fn garbage_calibration_is_rejected_with_the_key() {
    let dir = scratch("garbage-cal");
    let obs = dir.join("obs.csv");
    std::fs::write(&obs, format!("{HEADER}1,0,1.5707963267948966,15,0,0,640,512\n")).unwrap();
    let good = tspose_model::Calibration::paper().to_toml_string();
    let cases = [
        (good.replace("ax_px = 4739.41", "ax_px = 1e-300"), "camera.ax_px"),
        (good.replace("ay_px = 4739.77", "ay_px = 3e7"), "camera.ay_px"),
        (
            good.replace("width_px = 1280", "width_px = 4000000000")
                .replace("height_px = 1024", "height_px = 4000000000"),
            "camera.width_px",
        ),
        (
            good.replace("height_px = 1024", "height_px = 70000"),
            "camera.height_px",
        ),
        (good.replace("u0_px = 628.18", "u0_px = 5000.0"), "camera.u0_px"),
        (good.replace("v0_px = 510.67", "v0_px = -3.0"), "camera.v0_px"),
        (good.replace("k1 = 0.039", "k1 = 1e300"), "camera.k1"),
        (good.replace("k2 = -1.106", "k2 = -2e4"), "camera.k2"),
        (
            good.replace("theta_x_deg = -89.7123", "theta_x_deg = 1e300"),
            "camera_to_sensor.theta_x_deg",
        ),
    ];
    assert_each_refused_naming_its_key(&dir, &obs, &cases);
    std::fs::remove_dir_all(&dir).ok();
}

/// Issue 34, defect 14: rows without a pose are flagged on stderr, and a run in which no row
/// gives a pose fails (its output is still written: each row's status tells why).
#[test]
fn a_run_without_a_single_pose_fails() {
    let dir = scratch("no-pose");
    let cal = dir.join("ideal.toml");
    std::fs::write(&cal, tspose_model::Calibration::ideal().to_toml_string()).unwrap();
    let obs = dir.join("obs.csv");
    std::fs::write(
        &obs,
        format!("{HEADER}1,0,1.5707963267948966,15,0,0,2000,512\n2,0,1.5707963267948966,15,0.3,0,640,512\n"),
    )
    .unwrap();
    let out = run_pose(&cal, &obs);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("no row gave a pose")
            && stderr.contains("beam_outside_fov: 1")
            && stderr.contains("tilt_out_of_range: 1"),
        "{stderr}"
    );
    let status: Vec<String> = parse_output(&String::from_utf8(out.stdout).unwrap())
        .into_iter()
        .map(|r| r.2)
        .collect();
    assert_eq!(status, ["beam_outside_fov", "tilt_out_of_range"]);
    // One pose among failures: exit 0, the failures counted on stderr.
    std::fs::write(
        &obs,
        format!("{HEADER}1,0,1.5707963267948966,15,0,0,2000,512\n2,0,1.5707963267948966,15,0,0,640,512\n"),
    )
    .unwrap();
    let out = run_pose(&cal, &obs);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("1 of 2 rows have no pose"), "{stderr}");
    std::fs::remove_dir_all(&dir).ok();
}
